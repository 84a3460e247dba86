"""The merge-method registry (entry-point group ``sambar_artifacts.merge_methods``)."""

from __future__ import annotations

from ...constants import MERGE_METHOD_ENTRY_POINT_GROUP
from ...registry import Registry
from .base import MergeMethod

METHODS: Registry[type[MergeMethod]] = Registry("merge method", MERGE_METHOD_ENTRY_POINT_GROUP)
