# @package _global_
# Table A 'Tn=30': the baseline's places with the nuisance filter at Tn=30 %.
upd: {name: baseline, chunk: 10}
nuisance: {tn: 30.0}
selection: {name: pose}
