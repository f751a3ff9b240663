"""``make_jopat_pre_post_processors``: LeRobot's processor pipelines for the JOPAT policy.

The pipelines are LeRobot's own steps, as for its diffusion policy, less the normalisation: JOPAT
normalises actions and states with the min/max statistics in its world model's buffers (saved in
``model.safetensors``), and its encoders take uint8 frames, which the policy makes from LeRobot's
float ``[0, 1]`` images. So the pre-processor renames, adds the batch dim and moves to the device;
the post-processor moves the actions to the CPU. ``NormalizerProcessorStep`` /
``UnnormalizerProcessorStep`` are kept with the IDENTITY mapping of :class:`JOPATLeRobotConfig`, so a
user who switches a feature to MIN_MAX in the config gets LeRobot's normalisation with the
dataset statistics saved next to the policy.
"""
from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import (
    AddBatchDimensionProcessorStep,
    DeviceProcessorStep,
    NormalizerProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    RenameObservationsProcessorStep,
    UnnormalizerProcessorStep,
)
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
from lerobot.utils.constants import POLICY_POSTPROCESSOR_DEFAULT_NAME, POLICY_PREPROCESSOR_DEFAULT_NAME

from jopat_rl.lerobot.configuration_jopat import JOPATLeRobotConfig

__all__ = ["make_jopat_pre_post_processors"]


def make_jopat_pre_post_processors(
    config: JOPATLeRobotConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[PolicyProcessorPipeline[dict[str, Any], dict[str, Any]], PolicyProcessorPipeline[PolicyAction, PolicyAction]]:
    """The pre- and post-processor of a :class:`JOPATLeRobotConfig` policy (see the module docstring)."""
    input_steps = [
        RenameObservationsProcessorStep(rename_map={}),
        AddBatchDimensionProcessorStep(),
        DeviceProcessorStep(device=config.device),
        NormalizerProcessorStep(features={**config.input_features, **config.output_features},
                                norm_map=config.normalization_mapping, stats=dataset_stats),
    ]
    output_steps = [
        UnnormalizerProcessorStep(features=config.output_features, norm_map=config.normalization_mapping,
                                  stats=dataset_stats),
        DeviceProcessorStep(device="cpu"),
    ]
    return (
        PolicyProcessorPipeline[dict[str, Any], dict[str, Any]](steps=input_steps, name=POLICY_PREPROCESSOR_DEFAULT_NAME),
        PolicyProcessorPipeline[PolicyAction, PolicyAction](
            steps=output_steps, name=POLICY_POSTPROCESSOR_DEFAULT_NAME,
            to_transition=policy_action_to_transition, to_output=transition_to_policy_action),
    )
