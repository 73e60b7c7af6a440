# SGTT on cached latents of DyMesh-XL (paper: the 16/32/64-frame subsets, 50,000 steps each,
# batch 8). Encode each subset once with the VAE bundle the model uses:
#   python -m amm_lightning.encode_latents --bundle exports/vae_curriculum --data-dir data \
#       --shards DM_8192v_16f_train DM_8192v_16f_val ... --out data/latents
# Latent batches bucket by chunk count and token count (token_buckets); max_tokens, when set,
# bounds padded tokens x chunks x batch size.
defaults:
  - stages_curriculum
  - _self_
_target_: amm_lightning.data.latent_datamodule.SGTTDataModule
source: latents
data_dir: ${paths.data_dir}/latents
vae_bundle: ${oc.select:model.vae_bundle,null}
steps_per_stage: 50000
batch_size: 8
token_buckets: [8, 16, 32, 64, 96, 128, 192, 256, 384, 512, 768, 1024]
shuffle_buffer: 256
