"""The data layer: LeRobot v3.0 datasets (read/write, v2.1 read), stats, resampling, transforms, loader.

```python
from traj2action.data import DatasetWriter, Dataset, robot_features, human_features
```
The loader (``traj2action.data.loader``) is the only part that imports torch.
"""

from .errors import DatasetError
from .features import human_features, infer_embodiment, robot_features
from .reader import Dataset
from .stats import Stats, compute_stats
from .writer import DatasetWriter

__all__ = [
    "Dataset",
    "DatasetError",
    "DatasetWriter",
    "Stats",
    "compute_stats",
    "human_features",
    "infer_embodiment",
    "robot_features",
]
