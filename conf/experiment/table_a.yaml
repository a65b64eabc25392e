# @package _global_
# Table A / Table B / Fig. E of the paper on the synthetic city, as one Hydra multirun over the rows:
#   placechange -m experiment=table_a row=baseline,random_ref,tn30_ts100,tn30,ts80,time80,ts100,time100,ts120,time120,tn30_time100
#   python -m experiments.table_a        # runs the line above, then writes table_a.{md,csv,json} + fig_e.png
# About 6-9 min on 2 cores with warm features (each job reloads the cached arrays, none re-extracts).
# Every row also evaluates Tn in {10..50} on its own banks (no retraining) for Fig. E.
# Rows start from the paper's configuration (experiment/paper.yaml), whatever the defaults are.
defaults:
  - paper
  - _self_
experiment:
  name: table_a
  figures: false
  tn_sweep: [10, 20, 30, 40, 50]
hydra:
  sweep:
    dir: multirun/table_a/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${hydra.runtime.choices.row}
