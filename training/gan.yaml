# Unpaired CloudyNoon -> other-weather translation (issue 14; slamsteer.learn.gan).
# One generator conditioned on the target weather (eval/bench_gan.py speed: the families cost
# about the same per image pair here; this one shares every layer across all weathers).
# On a shared machine start it with OMP_WAIT_POLICY=PASSIVE in the environment: torch's threads
# otherwise spin at every op and a loaded machine ran it 8-11x slower (same weights bit for bit;
# eval/bench_gan.py speed and slamsteer.learn.gan.spin_warning).
model: gan
arch: conditional       # conditional | combogan | cyclegan (one CycleGAN per weather)
source: null            # labels dataset of CloudyNoon (e.g. /tmp/lap3/ds)
source_runs: null       # its run folders (gt/poses.txt, for the pairing guard)
data: null              # --data: labels(-gt) dataset of the target weathers' recordings
data_runs: null         # its run folders
source_weather: CloudyNoon
weathers: [HardRainNoon, HardRainSunset, WetCloudyNoon, CloudySunset, MidRainSunset,
           ClearSunset, ClearNoon, WetSunset, WetCloudySunset, WetNoon,
           Default, MidRainyNoon, SoftRainNoon, SoftRainSunset]
image_size: 128         # 256 (or more) with a GPU: a config value away
ngf: 16
n_blocks: 6
ndf: 16
batch_size: 4
epochs: 20              # x steps_per_epoch x batch_size = 40,000 image pairs (~2.9k a weather)
steps_per_epoch: 500    # a checkpoint (last.pt) every 500 steps: --resume loses at most these
lr: 2.0e-4
beta1: 0.5
lambda_cycle: 10.0
tile_m: 20.0            # domain split: 20 m tiles, (i + j) mod 3 = source / target / held-out
pair_radius_m: 1.0      # the pairing guard
val_images: 64
seed: 0
