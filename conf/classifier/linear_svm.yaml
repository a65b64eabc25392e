# One linear hinge-loss SVM per place; C=null -> SVMlight's default 1/mean(x.x).
family: linear_svm
loss: hinge
c: null
c_points: null  # C as a per-point weight: C * c_points / n for a place of n points
scaling: l2
steps: 300
tol: 1e-4
place_chunk: 256
threads: 0
workers: threads  # or processes: worker processes pinned one per core (large banks)
max_points: 2048
