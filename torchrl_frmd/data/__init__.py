"""Expert demonstrations: collection (:mod:`.collect`), the windowed replay buffer (:mod:`.dataset`), the
typed facts of a dataset (:mod:`.info`) and the pieces that let a stock ``torchrl.trainers.Trainer`` train on it
(:mod:`.trainer`).

Nothing here imports a simulator at import time: the experts open theirs when an episode runs.
"""

from torchrl_frmd.data.collect import collect_demos
from torchrl_frmd.data.dataset import DemoDataset, load_demos
from torchrl_frmd.data.info import DatasetInfo
from torchrl_frmd.data.trainer import OfflineCollector, OfflineReplayBufferTrainer

__all__ = ["collect_demos", "DemoDataset", "load_demos", "DatasetInfo", "OfflineCollector",
           "OfflineReplayBufferTrainer"]
