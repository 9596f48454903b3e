"""Training datasets for the Gondola planner, generated from demonstrations in the pybullet stand-in.

Three datasets, as the paper builds them (docs/datasets.md has the on-disk format):

- robot grounded planning (`planning.jsonl`): per keystep of a demonstration, the K views, the
  instruction, the history of plans, the next plan with masks of its phrases;
- multi-view referring expressions (`referring.jsonl`): every named object at each keystep;
- pseudo long-horizon tasks (`long_horizon.jsonl`): pairs of demonstrations of different tasks.

Modules: `keysteps` (keystep detection), `expert` (one demonstration with the oracle planner and
the geometric policy, captured), `rle` (COCO run-length encoding), `records` (the JSONL lines and
the episode folder), `long_horizon` (pairs and joint instructions), `build` (generation: workers,
resume, manifest), `validate`, `stats`, `show`. Nothing here imports torch.
"""
