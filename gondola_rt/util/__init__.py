"""Small helpers every room uses: counts checked against the machine (`counts`), did-you-mean
for a mistyped name (`suggest`), the provenance block of a result (`provenance`), and the
append-only per-episode results log (`results_log`)."""
