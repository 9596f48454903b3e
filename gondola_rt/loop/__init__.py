"""The closed loop, one implementation for the sim and the real cell: observe, plan, ground, fuse,
act, re-plan (`episode`), with every pose checked by the safety envelope (`safety`) before it runs.
"""

from gondola_rt.loop.episode import STAGES, EpisodeResult, StepLog, label_images, run_episode

__all__ = ["STAGES", "EpisodeResult", "StepLog", "label_images", "run_episode"]
