# SGTT on cached latents of one subset: DM_8192v_16f (50,000 steps, batch 8); see
# latents_curriculum.yaml for making them.
defaults:
  - stages_16f
  - _self_
_target_: amm_lightning.data.latent_datamodule.SGTTDataModule
source: latents
data_dir: ${paths.data_dir}/latents
vae_bundle: ${oc.select:model.vae_bundle,null}
steps_per_stage: 50000
batch_size: 8
