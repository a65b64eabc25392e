# @package _global_
# Extra row: the full method with the time cue at the Ts=100 place count (appearance vs time under Tn=30).
upd: {name: time, num_places: null, places_per_frame: 0.03796}
nuisance: {tn: 30.0}
selection: {name: pose}
