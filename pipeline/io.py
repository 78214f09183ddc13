"""The NetCDF data contract (SPEC section 6) and the files that carry it: the one name
every stage imports (``from pipeline import io``). Every stage reads and writes field,
probe and reconstruction files through it, and no other module spells a variable name
or a unit. It gathers three modules of one concern each:

- :mod:`pipeline.contract`: the variables' names and units, the CF attributes and the
  provenance a file carries (version, scene, the settings' and files' SHA-256 keys),
  the field and probe Datasets, and their checks;
- :mod:`pipeline.files`: reading a file whole with a clear error, and writing every
  output atomically, NetCDF compressed and CF-clean;
- :mod:`pipeline.foreign`: another solver's field file brought to the contract form
  (aliases, a ``--var`` name map, units converted).
"""

from pipeline.contract import (
    CONVENTIONS, COORDINATES, DERIVED, PRIMARY, PROBE, PROBE_COORDINATES, SCORED, VARIABLES, X, Z, add_derived,
    check_admissible, field_dataset, file_sha256, now_utc, probe_dataset, project_version, scene_attributes,
    settings_sha256, validate_field, validate_probes,
)
from pipeline.files import (
    MODEL_H5_FORMAT_V1, atomic_output, hdf5_member_name, netcdf_encoding, open_dataset, read_field, read_probes,
    remove_orphaned_temporaries, write_atomic, write_bytes_atomic,
)
from pipeline.foreign import (
    ALIASES, GAS_FRACTION_ALIASES, U_Z_WHEN_AXIAL_IS_Y, VECTOR_ALIASES, VECTOR_DIMENSIONS, X_ALIASES, Z_ALIASES,
    normalise_field, parse_name_map, read_any_field, si_factor,
)

__all__ = [
    "CONVENTIONS", "COORDINATES", "DERIVED", "PRIMARY", "PROBE", "PROBE_COORDINATES", "SCORED", "VARIABLES", "X", "Z",
    "add_derived", "check_admissible", "field_dataset", "file_sha256", "now_utc", "probe_dataset", "project_version",
    "scene_attributes", "settings_sha256", "validate_field", "validate_probes",
    "MODEL_H5_FORMAT_V1", "atomic_output", "hdf5_member_name", "netcdf_encoding", "open_dataset", "read_field",
    "read_probes", "remove_orphaned_temporaries", "write_atomic", "write_bytes_atomic",
    "ALIASES", "GAS_FRACTION_ALIASES", "U_Z_WHEN_AXIAL_IS_Y", "VECTOR_ALIASES", "VECTOR_DIMENSIONS", "X_ALIASES",
    "Z_ALIASES", "normalise_field", "parse_name_map", "read_any_field", "si_factor",
]
