# The paper's single-trajectory VO model: the reference run only, target dy (m).
model: vo_single
data: null          # --data DATASET (a 'slamsteer labels' folder)
target: null        # the kind's default: dy
ground_truth: false # reads no ground-truth column
weathers: [CloudyNoon]
seed: 0
epochs: 30
batch_size: 64
lr: 1.0e-4          # Adam, the paper's learning rate
block_m: 10.0       # split: route-distance blocks of 10 m,
val_every: 10       # every 10th block (10 % of the road) is validation, the same for every run
val_offset: 5
gap_m: 1.0          # training frames within 1 m of a validation block are dropped
