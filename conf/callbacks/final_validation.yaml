# a validation pass after the last step when the run ends inside an epoch (short runs:
# trainer.max_steps=20 with 50-step epochs); null turns it off
final_validation:
  _target_: amm_lightning.modules.callbacks.FinalValidation
