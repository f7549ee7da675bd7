"""GPT-Driver planning format, data loaders, synthetic scenes and metrics (no torch, no side effects).

Modules: ``prompt`` (byte-exact rendering), ``parser`` (answer -> (6,2)), ``loaders`` (real files,
every pickle through one restricted unpickler, internal ground-truth layout), ``collision`` and
``metrics`` (scoring), ``synthetic`` (generator), ``baselines`` (extrapolation), ``figures``
(matplotlib, lazily).
"""
from .loaders import (
    DataFormatError,
    GroundTruth,
    UnsafePickleError,
    load_ground_truth,
    load_info,
    load_messages,
    load_pickle,
    load_predictions,
    load_split,
    write_predictions,
)
from .parser import parse_answers, parse_trajectory, parse_trajectory_lenient
from .prompt import (
    META_ACTIONS,
    SYSTEM_MESSAGE,
    meta_action,
    notable_objects,
    render_assistant_message,
    render_messages,
    render_user_message,
)

__all__ = [
    "DataFormatError", "GroundTruth", "META_ACTIONS", "SYSTEM_MESSAGE", "UnsafePickleError", "load_ground_truth",
    "load_info", "load_messages", "load_pickle", "load_predictions", "load_split", "meta_action", "notable_objects",
    "parse_answers",
    "parse_trajectory", "parse_trajectory_lenient", "render_assistant_message", "render_messages",
    "render_user_message", "write_predictions",
]
