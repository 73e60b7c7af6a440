"""Plain nn.Module networks (no Lightning here)."""

from .dymesh_vae import PRESETS, DyMeshVAEFlex, EncoderOutput, ShapeEncoding, VAEOutput
from .hop_bands import HopBands, hop_bands
from .topology import TopologyPlan, plan_topology

__all__ = ["PRESETS", "DyMeshVAEFlex", "EncoderOutput", "ShapeEncoding", "VAEOutput", "HopBands", "hop_bands",
           "TopologyPlan", "plan_topology"]
