"""The study machinery behind the scripts experiments.compare, experiments.sensitivity and
experiments.benchmark, one module per concern; the arrows point one way:

    cli, stats  <-  checks, outdir  <-  shards  <-  checkpoints  <-  report  <-  training  <-  engines  <-  runner

cli (argument parsing, values, one-line errors), checks (a study's plan checked before any work),
outdir (the --out folder and its marker, atomic writes), stats, shards (runs dealt to shards, a
shard's job), checkpoints (checkpoint and manifest format, resuming), report (summaries and result
files), training (one shard; local worker processes), engines (local/Ray registry), runner (run_study).
"""
