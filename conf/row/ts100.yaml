# @package _global_
# Table A 'Ts=100': appearance cue at the paper's Ts=100 place density (0.03796 places/frame), Tn=0.
upd: {name: appearance, threshold: null, target_places: null, places_per_frame: 0.03796}
nuisance: {tn: 0.0}
selection: {name: pose}
