"""The CVAE's dataset: binarised TSDF grids from simulated flights, bit-packed in verified shards (thesis 3.6.1).

* ``generate``: privileged collision-free flights through randomised worlds, the onboard TSDF, one sample per
  LiDAR frame (``GenerationConfig``, ``ShardGenerator``).
* ``store``: atomic shard files, the manifest with checksums, and ``ShardedOccupancyDataset``, the memory-mapped
  loader the CVAE trainer consumes.
* ``runner``: presets, resumable generation on local processes or Ray, and ``latentpilot-gen-dataset``.
"""

from training.dataset.generate import GenerationConfig, ShardData, ShardGenerator
from training.dataset.packing import GRID_SHAPE_ZYX, pack_grids, packed_size, unpack_grids
from training.dataset.runner import DATASET_PRESETS, DatasetPreset, GenerationReport, generate_dataset
from training.dataset.store import (
    DatasetConfigMismatch,
    DatasetIntegrityError,
    Manifest,
    ShardedOccupancyDataset,
    ShardRecord,
    open_dataset,
    verify_shard,
)

__all__ = [
    "DATASET_PRESETS",
    "GRID_SHAPE_ZYX",
    "DatasetConfigMismatch",
    "DatasetIntegrityError",
    "DatasetPreset",
    "GenerationConfig",
    "GenerationReport",
    "Manifest",
    "ShardData",
    "ShardGenerator",
    "ShardRecord",
    "ShardedOccupancyDataset",
    "generate_dataset",
    "open_dataset",
    "pack_grids",
    "packed_size",
    "unpack_grids",
    "verify_shard",
]
