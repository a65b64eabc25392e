# @package _global_
# Table A 'Ts=80': appearance cue at the paper's Ts=80 place density (0.02386 places/frame), Tn=0.
upd: {name: appearance, threshold: null, target_places: null, places_per_frame: 0.02386}
nuisance: {tn: 0.0}
selection: {name: pose}
