"""Joint action–visual flow generation of PACT-WAM (paper §III-C), one import for all of it.

* ``flow_layout``  — ``position_layout`` / ``attention_mask``: sequence layout and block-causal mask;
* ``flow_model``   — ``FlowConfig``, ``FlowTransformer`` (F_θ with heads g_a, g_v), ``ContextKV``,
  ``save_flow`` / ``load_flow``;
* ``flow_loss``    — ``FlowMatchingLoss``, the CFM objective as a TorchRL ``LossModule``;
* ``flow_sampler`` — ``euler_integrate`` and ``JointFlowSampler``, the fixed-schedule Euler sampler.

Flow time: ``s = 0`` is noise, ``s = 1`` is data.
"""

from .flow_layout import VARIANTS, PositionLayout, attention_mask, position_layout
from .flow_loss import TIME_SAMPLING, FlowMatchingLoss, sample_flow_time
from .flow_model import ContextKV, FlowConfig, FlowTransformer, flow_fingerprint, load_flow, save_flow
from .flow_sampler import JointFlowSampler, euler_integrate

__all__ = [
    "VARIANTS",
    "PositionLayout",
    "position_layout",
    "attention_mask",
    "FlowConfig",
    "ContextKV",
    "FlowTransformer",
    "save_flow",
    "load_flow",
    "flow_fingerprint",
    "FlowMatchingLoss",
    "TIME_SAMPLING",
    "sample_flow_time",
    "euler_integrate",
    "JointFlowSampler",
]
