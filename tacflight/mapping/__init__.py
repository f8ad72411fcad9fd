"""Mapping (paper II-A): the voxel map over V, depth-frame integration, the distance field."""

from tacflight.mapping.grid import VoxelGrid
from tacflight.mapping.voxel_map import FREE, OCCUPIED, UNEXPLORED, MapUpdate, VoxelMap

__all__ = ["FREE", "OCCUPIED", "UNEXPLORED", "MapUpdate", "VoxelGrid", "VoxelMap"]
