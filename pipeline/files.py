"""Reading and writing the project's files: a NetCDF file opened whole (an unreadable one
is a :class:`BadInput`), field and probe files read and checked against the contract
(:mod:`pipeline.contract`), and every output written atomically (no half file, ever),
NetCDF compressed and CF-clean; the names of model.h5's members.
"""

from __future__ import annotations

import contextlib
import glob
import os
import tempfile
from pathlib import Path

import numpy as np
import xarray as xr

from cfd.errors import BadInput
from pipeline.contract import validate_field, validate_probes


@contextlib.contextmanager
def atomic_output(path: str | Path):
    """Yield a temporary path beside ``path``; on a clean exit rename it onto ``path``.

    A crash (or any exception) inside the block leaves the old file or none, never a
    half-written one, and removes the temporary file. A process killed outright
    (SIGKILL, a dask worker restarted mid-write) cannot remove it: the temporary's name
    carries the writer's PID, and the next write of the same file removes the
    temporaries of writers that are gone (:func:`remove_orphaned_temporaries`). The
    result gets the mode an ordinary new file gets (mkstemp makes 0600; results are
    shared and committed).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_orphaned_temporaries(path)
    handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp", dir=path.parent)
    os.close(handle)
    try:
        yield Path(temporary)
        mask = os.umask(0)
        os.umask(mask)
        os.chmod(temporary, 0o666 & ~mask)
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def remove_orphaned_temporaries(path: Path) -> list[Path]:
    """Remove the temporaries of ``path`` (``.<name>.<pid>.<random>.tmp``) whose writing
    process no longer exists on this machine; returns what was removed."""
    removed = []
    for candidate in path.parent.glob(f".{glob.escape(path.name)}.*.tmp"):
        middle = candidate.name[len(path.name) + 2: -len(".tmp")]
        pid_text = middle.split(".", 1)[0]
        if not pid_text.isdigit() or _process_alive(int(pid_text)):
            continue
        candidate.unlink(missing_ok=True)
        removed.append(candidate)
    return removed


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def netcdf_encoding(dataset: xr.Dataset) -> dict[str, dict]:
    """How each variable is stored: numeric data variables deflated (zlib level 4
    with the shuffle filter; float64 fields compress little: the pipe reference is
    4.2 MB against 5.4 MB), and no ``_FillValue`` on coordinates, which CF 1.10 section 2.5.1 forbids there
    (xarray adds one to float variables unless told not to)."""
    encoding: dict[str, dict] = {}
    for name, variable in dataset.variables.items():
        entry: dict = {}
        if name in dataset.coords:
            entry["_FillValue"] = None
        if name not in dataset.coords and np.issubdtype(variable.dtype, np.number) and variable.ndim > 0:
            entry.update(zlib=True, complevel=4, shuffle=True)
        encoding[name] = entry
    return encoding


def write_atomic(dataset: xr.Dataset, path: str | Path) -> Path:
    """Write ``dataset`` to ``path`` with netCDF4, atomically (:func:`atomic_output`),
    compressed and CF-clean (:func:`netcdf_encoding`)."""
    with atomic_output(path) as temporary:
        dataset.to_netcdf(temporary, engine="netcdf4", format="NETCDF4", encoding=netcdf_encoding(dataset))
    return Path(path)


#: model.h5's first format (anonymous ``k0``, ``k1``, ... members), still read
#: (:mod:`pipeline.train_stage`, and the figures' history reader).
MODEL_H5_FORMAT_V1 = "granular-pinn model.h5 v1"


def hdf5_member_name(key) -> str:
    """The HDF5 group or dataset name of a key of ``model.h5`` (format v2): its text, with
    '%' and '/' escaped (and '.' alone, which HDF5 reads as the group itself)."""
    text = str(key).replace("%", "%25").replace("/", "%2F")
    return "%2E" if text == "." else text


def write_bytes_atomic(data: bytes, path: str | Path) -> Path:
    """Atomic write of a small file (JSON, Markdown), through :func:`atomic_output`."""
    with atomic_output(path) as temporary:
        temporary.write_bytes(data)
    return Path(path)


def open_dataset(path: str | Path) -> xr.Dataset:
    """Open a NetCDF file fully into memory; an unreadable or truncated file is a
    :class:`BadInput`. Values are read as stored (no CF decoding of times), so that a
    file from another solver is never silently reinterpreted."""
    path = Path(path)
    if not path.is_file():
        raise BadInput(f"{path}: file not found")
    try:
        with xr.open_dataset(path, engine="netcdf4", decode_times=False) as dataset:
            return dataset.load()
    except Exception as error:  # netCDF4 raises OSError, RuntimeError, KeyError, ...
        reason = str(error).splitlines()[0] if str(error) else type(error).__name__
        raise BadInput(f"{path}: not a readable NetCDF file, or a truncated one ({reason})") from None


def read_field(path: str | Path) -> xr.Dataset:
    """Read a field file already in the SPEC section 6 form, validated."""
    dataset = open_dataset(path)
    validate_field(dataset, str(path))
    return dataset


def read_probes(path: str | Path) -> xr.Dataset:
    """Read and validate a probe file written by :func:`probe_dataset`."""
    dataset = open_dataset(path)
    validate_probes(dataset, str(path))
    return dataset
