# @package _global_
# Table A 'baseline': 10-frame places, no nuisance filter (Tn=0).
upd: {name: baseline, chunk: 10}
nuisance: {tn: 0.0}
selection: {name: pose}
