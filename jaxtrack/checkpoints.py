"""Training checkpoints with orbax-checkpoint: periodic, atomic, verified, keeping the last N, resumable exactly.

Layout of a checkpoint directory (one per saved step)::

    DIR/step_00000040/
        state/          orbax StandardCheckpointer item: the pytree's leaves as ``leaf_00000``, ``leaf_00001``, ...
        meta.json       step, the run's identity (config and its sha256), each leaf's tree path, shape, dtype and,
                        for PRNG keys, the key implementation; caller metadata
        manifest.json   sha256 and size of every other file of the checkpoint

The state is any pytree of arrays (parameters, optimiser state, PRNG keys, counters). Typed PRNG keys are stored as
their ``key_data`` (uint32) with the implementation's name and re-wrapped on restore, so a restored key draws
exactly what the saved one would have.

Atomicity: a checkpoint is written into a hidden staging directory ``DIR/.step_00000040.tmp-PID`` and renamed into
place only when orbax has finished, ``meta.json`` and ``manifest.json`` are written and flushed; a run killed while
saving (SIGKILL included) leaves at most a staging directory, which the next manager removes. After a save only the
newest ``keep`` checkpoints are kept.

Integrity: on restore the newest checkpoint's files are checked against its manifest (size and sha256); a missing,
truncated or altered file, or an orbax error while reading, marks it damaged: it is renamed ``step_N.damaged`` (kept
for inspection, never restored or pruned), a warning names it, and the previous checkpoint is tried.

Identity: the manager is opened with the run's identity (a plain-data dict, e.g. the resolved config); restoring a
checkpoint written under a different identity raises :class:`~jaxtrack.errors.ConfigError` naming the differing
keys, so that ``--resume`` never continues a run with another config.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import sys
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxtrack.errors import ConfigError, JaxtrackError

_STEP_DIR = re.compile(r"^step_(\d{8})$")
MANIFEST = "manifest.json"
META = "meta.json"


class Restored(NamedTuple):
    """A restored checkpoint: step, the state pytree (structure of the template) and the caller's metadata."""

    step: int
    state: Any
    metadata: dict
    path: Path


def identity_sha256(identity: dict) -> str:
    """SHA-256 of the canonical JSON of a plain-data identity dict."""
    return hashlib.sha256(json.dumps(identity, sort_keys=True, separators=(",", ":"), default=list).encode()).hexdigest()


def _flatten(data, prefix="") -> dict:
    if isinstance(data, dict):
        flat = {}
        for key, value in data.items():
            flat.update(_flatten(value, f"{prefix}{key}."))
        return flat or {prefix[:-1]: {}}
    return {prefix[:-1]: data}


def differing_keys(stored: dict, current: dict) -> list[str]:
    """Dotted keys whose values differ between two plain-data dicts (present in only one counts as differing)."""
    a, b = _flatten(json.loads(json.dumps(stored, default=list))), _flatten(json.loads(json.dumps(current, default=list)))
    return sorted(k for k in set(a) | set(b) if a.get(k, "<absent>") != b.get(k, "<absent>"))


def _file_digest(path: Path) -> tuple[str, int]:
    digest = hashlib.sha256()
    size = 0
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
            size += len(block)
    return digest.hexdigest(), size


def _manifest(directory: Path) -> dict:
    files = {}
    for path in sorted(directory.rglob("*")):
        if path.is_file() and path.name != MANIFEST:
            digest, size = _file_digest(path)
            files[str(path.relative_to(directory))] = {"sha256": digest, "size": size}
    return files


def verify(directory: str | Path) -> str | None:
    """None if every file of the checkpoint matches its manifest, else a short reason naming the first bad file."""
    directory = Path(directory)
    try:
        files = json.loads((directory / MANIFEST).read_text())["files"]
    except (OSError, ValueError, KeyError):
        return f"{MANIFEST} missing or unreadable"
    for name, expected in files.items():
        path = directory / name
        if not path.is_file():
            return f"{name} missing"
        digest, size = _file_digest(path)
        if size != expected["size"]:
            return f"{name} truncated ({size} of {expected['size']} bytes)"
        if digest != expected["sha256"]:
            return f"{name} altered (sha256 mismatch)"
    return None


def _write_json(path: Path, data) -> None:
    with open(path, "w") as handle:
        handle.write(json.dumps(data, indent=2, default=list) + "\n")
        handle.flush()
        os.fsync(handle.fileno())


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _is_key(leaf) -> bool:
    return hasattr(leaf, "dtype") and jnp.issubdtype(leaf.dtype, jax.dtypes.prng_key)


def _stderr_warning(message: str) -> None:
    print(f"warning: {message}", file=sys.stderr, flush=True)


class CheckpointManager:
    """Periodic, atomic, verified checkpoints of one run in ``directory`` (see the module docstring).

    Args:
      directory: where the ``step_N`` directories live (created if missing).
      identity: plain-data dict naming the run (its resolved config, hashes); stored with every checkpoint and
        compared on restore.
      keep: how many of the newest checkpoints to keep (>= 1).
      warn: called with a one-line message for damaged checkpoints (default: ``warning: ...`` on stderr).
    """

    def __init__(self, directory: str | Path, *, identity: dict, keep: int = 3, warn=_stderr_warning):
        if not (isinstance(keep, int) and keep >= 1):
            raise JaxtrackError(f"checkpoint.keep = {keep!r}: must be an integer >= 1")
        self.directory = Path(directory).resolve()
        self.identity = json.loads(json.dumps(identity, default=list))
        self.identity_sha256 = identity_sha256(self.identity)
        self.keep = keep
        self.warn = warn
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise JaxtrackError(f"checkpoint directory {str(self.directory)!r}: cannot create ({error.strerror})") from None
        for stale in self.directory.glob(".step_*.tmp-*"):  # left by a run killed while saving
            shutil.rmtree(stale, ignore_errors=True)

    def steps(self) -> list[int]:
        """Steps of the complete (renamed-into-place) checkpoints, ascending; damaged ones excluded."""
        found = []
        for path in self.directory.iterdir():
            match = _STEP_DIR.match(path.name)
            if match and path.is_dir():
                found.append(int(match.group(1)))
        return sorted(found)

    def path(self, step: int) -> Path:
        return self.directory / f"step_{step:08d}"

    def save(self, step: int, state, metadata: dict | None = None) -> Path:
        """Write ``state`` (pytree of arrays) as checkpoint ``step`` atomically, then keep only the newest ``keep``."""
        import orbax.checkpoint as ocp

        leaves_with_paths, _ = jax.tree_util.tree_flatten_with_path(state)
        items, described = {}, []
        for index, (key_path, leaf) in enumerate(leaves_with_paths):
            name = f"leaf_{index:05d}"
            entry = {"name": name, "path": jax.tree_util.keystr(key_path)}
            if _is_key(leaf):
                entry["key_impl"] = str(jax.random.key_impl(leaf))
                leaf = jax.random.key_data(leaf)
            array = np.asarray(jax.device_get(leaf))
            entry.update(shape=list(array.shape), dtype=str(array.dtype))
            items[name] = array
            described.append(entry)
        final = self.path(step)
        staging = self.directory / f".{final.name}.tmp-{os.getpid()}"
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir()
        checkpointer = ocp.StandardCheckpointer()
        checkpointer.save(staging / "state", items)
        checkpointer.wait_until_finished()
        checkpointer.close()
        meta = {
            "step": int(step),
            "identity": self.identity,
            "identity_sha256": self.identity_sha256,
            "leaves": described,
            "metadata": metadata or {},
        }
        _write_json(staging / META, meta)
        _write_json(staging / MANIFEST, {"algorithm": "sha256", "files": _manifest(staging)})
        _fsync_dir(staging)
        if final.exists():
            shutil.rmtree(final)
        os.replace(staging, final)
        _fsync_dir(self.directory)
        for old in self.steps()[: -self.keep]:
            shutil.rmtree(self.path(old), ignore_errors=True)
        return final

    def _set_aside(self, path: Path, reason: str, fallback: str) -> None:
        self.warn(f"checkpoint {path.name} is damaged ({reason}); {fallback}")
        target = path.with_name(path.name + ".damaged")
        shutil.rmtree(target, ignore_errors=True)
        try:
            os.replace(path, target)
        except OSError:
            shutil.rmtree(path, ignore_errors=True)

    def _check_identity(self, meta: dict, path: Path) -> None:
        if meta.get("identity_sha256") == self.identity_sha256:
            return
        keys = differing_keys(meta.get("identity", {}), self.identity)
        shown = ", ".join(keys[:8]) + (f" (+{len(keys) - 8} more)" if len(keys) > 8 else "")
        raise ConfigError(
            f"--resume: {path.parent} holds checkpoints of a different config (differing keys: {shown or 'none'}); "
            "resume with the same config or choose another --out"
        )

    def restore_latest(self, template) -> Restored | None:
        """The newest intact checkpoint restored into the structure of ``template`` (a pytree like the saved state;
        its leaves' values are ignored), or None if there is none. Damaged checkpoints are set aside with a warning
        (module docstring); a checkpoint of another identity raises :class:`ConfigError`."""
        import orbax.checkpoint as ocp

        template_leaves = jax.tree_util.tree_flatten_with_path(template)[0]
        steps = self.steps()
        for position in range(len(steps) - 1, -1, -1):
            path = self.path(steps[position])
            fallback = f"falling back to {self.path(steps[position - 1]).name}" if position else "no earlier checkpoint"
            reason = verify(path)
            if reason is None:
                try:
                    meta = json.loads((path / META).read_text())
                except (OSError, ValueError) as error:
                    reason = f"{META}: {error}"
            if reason is not None:
                self._set_aside(path, reason, fallback)
                continue
            self._check_identity(meta, path)
            described = meta["leaves"]
            paths_now = [jax.tree_util.keystr(p) for p, _ in template_leaves]
            if [d["path"] for d in described] != paths_now:
                raise JaxtrackError(
                    f"checkpoint {path}: its state has another structure than this run's "
                    f"({len(described)} leaves saved, {len(paths_now)} expected); choose another --out"
                )
            target = {d["name"]: np.zeros(d["shape"], d["dtype"]) for d in described}
            try:
                checkpointer = ocp.StandardCheckpointer()
                items = checkpointer.restore(path / "state", target)
                checkpointer.close()
            except Exception as error:  # orbax raises many types; any of them means an unreadable checkpoint
                self._set_aside(path, f"orbax: {type(error).__name__}", fallback)
                continue
            leaves = []
            for entry in described:
                value = jnp.asarray(items[entry["name"]])
                if "key_impl" in entry:
                    value = jax.random.wrap_key_data(value, impl=entry["key_impl"])
                leaves.append(value)
            state = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(template), leaves)
            return Restored(int(meta["step"]), state, meta.get("metadata", {}), path)
        return None
