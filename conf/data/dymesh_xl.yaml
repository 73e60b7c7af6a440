# Cluster default: the paper's DyMesh-XL curriculum, 16 -> 32 -> 64 frames on the
# DM_8192v subsets (VAE: 30,000 steps per subset, batch 16). SGTT reuses it with
# data.steps_per_stage=50000 data.batch_size=8.
# Trainer: max_steps = 3 x steps_per_stage, reload_dataloaders_every_n_epochs=1,
# use_distributed_sampler=false (see amm_lightning/data/datamodule.py).
_target_: amm_lightning.data.datamodule.MeshDataModule
data_dir: ${paths.data_dir}
steps_per_stage: 30000
batch_size: 16
max_tokens: null        # e.g. 131072 (vertex slots x chunks) for a constant-memory batch
stages:
  - {name: 16f, frames: 16, train: DM_8192v_16f_train, val: DM_8192v_16f_val, test: DM_8192v_16f_test}
  - {name: 32f, frames: 32, train: DM_8192v_32f_train, val: DM_8192v_32f_val, test: DM_8192v_32f_test}
  - {name: 64f, frames: 64, train: DM_8192v_64f_train, val: DM_8192v_64f_val, test: DM_8192v_64f_test}
vertex_buckets: [64, 128, 256, 512, 768, 1024, 1536, 2048, 3072, 4096, 6144, 8192]  # sqrt(2) steps: ~8% padded slots
max_vertices: 8192
epoch_steps: 1000       # loader rebuild interval; also cut at stage boundaries
num_workers: 8
val_num_workers: 4
# per worker (x num_workers per rank). Memory per buffered sample ~12 T N bytes of
# vertices + 12 N of normals (+ ~200 N of faces/edges per distinct mesh): ~1.6 MB at 8192v/16f,
# ~6.4 MB at 8192v/64f, so 128 x 8 workers = ~1-6 GB per rank at the largest meshes.
# data_prep shuffles samples across a subset's shards, and each worker reads its shards
# in a fresh random order every pass: the buffer only has to mix within a shard.
shuffle_buffer: 128
val: null               # null: each stage validates on its own subset
test: null
val_batch_size: null    # null: the stage's batching
val_max_tokens: null
min_frames: 2
# VAE training only: probability that a clip gets a random rigid motion (turn about a random
# axis, drift, hops) composed on (amm_lightning/data/augment.py); 0 = the paper's data as is
motion_augment: 0.0
# VAE training only: probability that a clip is turned, every frame alike, to a random heading
# about +y (for data written in its shapes' own frame: data_prep --synthetic-orientation fixed)
heading_augment: 0.0
compute_normals: true
topology_cache: 64      # per-worker LRU of per-mesh edge lists (windows of a clip share faces)
# PLTA topology plans (hop bands + sparse layout) built in the loader workers, batch key
# "topology_plan"; auto = the options of the model's network (DyMeshVAEFlex.plan_options),
# null = the network plans in the training step (cached per process)
plan_topology: auto
pin_memory: true
prefetch_factor: 2
seed: ${seed}
