"""TensorDict-ready building blocks of JOPAT."""

from jopat_rl.modules.ddim import DDIMSampler
from jopat_rl.modules.joint_dit import JointDiT
from jopat_rl.modules.latent_encoder import (
    LatentHead,
    LatentPatchifier,
    PooledPixelLatentEncoder,
    SDXLVAELatentEncoder,
)
from jopat_rl.modules.modality import ModalityPart
from jopat_rl.modules.normalizer import Normalizer
from jopat_rl.modules.observation_encoder import ObservationEncoder
from jopat_rl.modules.parts import ActionPart, LatentPart, TrackCoordinates, TrackPart, VisibilityPart, default_parts
from jopat_rl.modules.policy import JOPATActor, make_jopat_policy
from jopat_rl.modules.task_encoder import TaskEmbedding, TextTaskEncoder, task_index_of
from jopat_rl.modules.track_patchifier import TrackHead, TrackPatchifier, VisibilityHead
from jopat_rl.modules.world_model import JOPATWorldModel

__all__ = [
    "DDIMSampler",
    "JointDiT",
    "LatentHead",
    "LatentPatchifier",
    "PooledPixelLatentEncoder",
    "SDXLVAELatentEncoder",
    "ModalityPart",
    "ActionPart",
    "LatentPart",
    "TrackPart",
    "TrackCoordinates",
    "VisibilityPart",
    "default_parts",
    "Normalizer",
    "ObservationEncoder",
    "JOPATActor",
    "make_jopat_policy",
    "TaskEmbedding",
    "TextTaskEncoder",
    "task_index_of",
    "TrackHead",
    "TrackPatchifier",
    "VisibilityHead",
    "JOPATWorldModel",
]
