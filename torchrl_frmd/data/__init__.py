"""Expert demonstrations: collection (:mod:`.collect`), the windowed replay buffer (:mod:`.dataset`) and the
typed facts of a dataset (:mod:`.info`).

Nothing here imports a simulator at import time: the experts open theirs when an episode runs.
"""

from torchrl_frmd.data.collect import collect_demos
from torchrl_frmd.data.dataset import DemoDataset, load_demos
from torchrl_frmd.data.info import DatasetInfo

__all__ = ["collect_demos", "DemoDataset", "load_demos", "DatasetInfo"]
