curriculum:
  _target_: amm_lightning.data.curriculum.CurriculumCallback
