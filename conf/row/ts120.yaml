# @package _global_
# Table A 'Ts=120': appearance cue at the paper's Ts=120 place density (0.05471 places/frame), Tn=0.
upd: {name: appearance, threshold: null, target_places: null, places_per_frame: 0.05471}
nuisance: {tn: 0.0}
selection: {name: pose}
