# @package _global_
# Table A 'random ref': the baseline with a seeded random place per query (no pose prior).
upd: {name: baseline, chunk: 10}
nuisance: {tn: 0.0}
selection: {name: random}
