# Beyond the paper: every run, target gt_dy (the same label definition on ground-truth poses).
model: gt_labels
data: null          # --data DATASET (a 'slamsteer labels' folder)
target: gt_dy       # ground truth: only for separating VO error from learning error
ground_truth: true  # reads the gt_dy column
weathers: [CloudyNoon]
seed: 0
epochs: 30
batch_size: 64
lr: 1.0e-4          # Adam, the paper's learning rate
block_m: 10.0       # split: route-distance blocks of 10 m,
val_every: 10       # every 10th block (10 % of the road) is validation, the same for every run
val_offset: 5
gap_m: 1.0          # training frames within 1 m of a validation block are dropped
