"""Reading and writing data: rosbag2 bags (:mod:`.bags`) and results (:mod:`.results`).

Bag time stays integer nanoseconds inside this package; an :class:`~furuta_model.experiment.Experiment`
carries float seconds from its first sample.
"""
from .bags import BagWriter, bag_writer, read_experiment, read_experiments, write_experiment_bag

__all__ = ["BagWriter", "bag_writer", "read_experiment", "read_experiments", "write_experiment_bag"]
from .results import read_result, result_to_dict, write_result  # noqa: E402

__all__ += ["read_result", "result_to_dict", "write_result"]
