"""torchrl-vdrl: Value Diffusion Reinforcement Learning on TorchRL."""
from .critic import DiffusionCritic
from .denoiser import DenoisingMLP
from .loss import VDRLLoss
from .normalization import ReturnNormalizer
from .schedule import NoiseSchedule
from .target import SampleSelectionTarget

__version__ = "0.1.0"

__all__ = [
    "DenoisingMLP",
    "DiffusionCritic",
    "NoiseSchedule",
    "ReturnNormalizer",
    "SampleSelectionTarget",
    "VDRLLoss",
    "__version__",
]
