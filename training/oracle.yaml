# The paper's oracle: the true steering angle (rad), all 15 weathers ('slamsteer labels-gt' data).
model: oracle
data: null          # --data DATASET (a 'slamsteer labels-gt' folder)
target: gt_steering_rad  # the simulator's steering
ground_truth: true  # reads the gt_steering_rad column
weathers: null      # all weathers of the dataset
seed: 0
epochs: 30
batch_size: 64
lr: 1.0e-4          # Adam, the paper's learning rate
block_m: 10.0       # split: route-distance blocks of 10 m,
val_every: 10       # every 10th block (10 % of the road) is validation, the same for every run
val_offset: 5
gap_m: 1.0          # training frames within 1 m of a validation block are dropped
