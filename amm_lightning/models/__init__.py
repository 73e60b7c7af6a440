"""Plain nn.Module networks (no Lightning here)."""

from .dymesh_vae import PRESETS, DyMeshVAEConfig, DyMeshVAEFlex, EncoderOutput, ShapeEncoding, VAEOutput
from .hop_bands import HopBands, hop_bands
from .sgtt import SGTT, SGTT_PRESETS, SGTTConfig
from .topology import TopologyPlan, plan_topology

__all__ = ["PRESETS", "DyMeshVAEConfig", "DyMeshVAEFlex", "EncoderOutput", "ShapeEncoding", "VAEOutput", "HopBands",
           "hop_bands", "SGTT", "SGTT_PRESETS", "SGTTConfig", "TopologyPlan", "plan_topology"]
