# Laptop demo: one open-ended 16-frame stage on the shards `make demo` builds under
# ${paths.data_dir}/demo (procedural clips + the real glTF samples). Your own shards:
# data.data_dir=DIR, the --out folder of `python -m data_prep FILES --windows 16 --subsets 4096`.
defaults:
  - dymesh_xl
  - _self_
data_dir: ${paths.data_dir}/demo
steps_per_stage: null
batch_size: 4
stages:
  - {name: 16f, frames: 16, train: DM_4096v_16f_train, val: DM_4096v_16f_val, test: DM_4096v_16f_test}
max_vertices: 4096
epoch_steps: 50
num_workers: 0
val_num_workers: 0
# ~0.2 MB per demo sample in the buffer (mean 178 KB of vertices/faces, plus normals):
# ~50 MB. Larger buffers mix more but repeat more samples in a short run (300 steps:
# 944 of 987 distinct at 256, 842 at 1000; python -m amm_lightning.data.coverage)
shuffle_buffer: 256
pin_memory: false
