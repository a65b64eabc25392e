# @package _global_
# Table A '(time cue)' beside Ts=100: the same number of places by the time cue, Tn=0.
upd: {name: time, num_places: null, places_per_frame: 0.03796}
nuisance: {tn: 0.0}
selection: {name: pose}
