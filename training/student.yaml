# The weather-robust student (issue 14; slamsteer.learn.student): the teacher's SAP frozen, its
# FEM trained so that FEM(G(I_A, w)) matches the teacher's FEM(I_A) for every target weather w.
# On a shared machine: OMP_WAIT_POLICY=PASSIVE in the environment, as for training/gan.yaml.
model: student
data: null              # --data: the teacher's CloudyNoon labels dataset (e.g. /tmp/lap3/ds)
teacher: null           # the teacher's best.pt (vo_multi trained in CloudyNoon)
gan: null               # the translation's last.pt (slamsteer train training/gan.yaml)
weathers: null          # null = every weather of the GAN
keep_source: true       # CloudyNoon itself (untranslated) is one of the choices
epochs: 6
steps_per_epoch: 200    # 6 x 200 x 32 = 38,400 samples
batch_size: 32
lr: 1.0e-4
val_images: 128
seed: 0
