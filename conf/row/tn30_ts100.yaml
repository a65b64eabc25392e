# @package _global_
# Table A 'Tn=30 Ts=100': the full method, appearance cue at the Ts=100 density and Tn=30 %.
upd: {name: appearance, threshold: null, target_places: null, places_per_frame: 0.03796}
nuisance: {tn: 30.0}
selection: {name: pose}
