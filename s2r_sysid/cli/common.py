"""Shared CLI plumbing, re-exported from the library (``s2r_sysid.jsonio``, ``s2r_sysid.outputs``)."""

from __future__ import annotations

from s2r_sysid.jsonio import finite, to_jsonable, write_config, write_json  # noqa: F401  (re-exported)
from s2r_sysid.outputs import (default_run_dir, disjoint_heldout, existing_files,  # noqa: F401  (re-exported)
                               file_identity)

__all__ = ["default_run_dir", "disjoint_heldout", "existing_files", "file_identity", "finite", "to_jsonable",
           "write_config", "write_json"]
