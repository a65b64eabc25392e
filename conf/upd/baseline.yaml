# The paper's baseline: fixed places of 10 frames (17310 frames -> 1731 SVMs).
name: baseline
chunk: 10
