"""File names and format constants shared by every module (one place, like PEFT's constants)."""

from __future__ import annotations

SPEC_VERSION = "1.1"
FORMAT_NAME = "sambar-bundle"

MANIFEST_NAME = "sambar.json"
WEIGHTS_NAME = "model.safetensors"
WEIGHTS_INDEX_NAME = "model.safetensors.index.json"
IMPORTANCE_NAME = "importance.safetensors"
IMPORTANCE_INDEX_NAME = "importance.safetensors.index.json"
CARD_NAME = "README.md"

# Hugging Face's default shard size; above it weights are split into model-0000i-of-0000N files.
DEFAULT_MAX_SHARD_BYTES = 5 * 1024**3
# safetensors refuses headers above this size (safetensors/src/tensor.rs MAX_HEADER_SIZE).
SAFETENSORS_MAX_HEADER_BYTES = 100_000_000

IMPORTANCE_ESTIMATOR = "diagonal-empirical-fisher"

# Extensions of pickle-based formats that are never opened.
PICKLE_SUFFIXES = (".bin", ".pt", ".pth", ".pkl", ".pickle", ".ckpt")

# Entry-point groups through which installed packages add plug-ins (see docs/extending.md).
POLICY_ENTRY_POINT_GROUP = "sambar_artifacts.policies"
METHOD_ENTRY_POINT_GROUP = "sambar_artifacts.methods"
MERGE_METHOD_ENTRY_POINT_GROUP = "sambar_artifacts.merge_methods"
SUITE_ENTRY_POINT_GROUP = "sambar_artifacts.suites"

# safetensors __metadata__ key under which `sambar fisher` stores the importance provenance (JSON).
PROVENANCE_METADATA_KEY = "sambar_provenance"

# The importance estimators (sambar_artifacts.estimators) and training precisions (sambar_artifacts.hardware).
ESTIMATORS = ("empirical", "expected")
PRECISIONS = ("fp32", "bf16")
