"""`jit`: jax.jit whose traced and lowered programs are kept on disk (jax.export), beside JAX's
persistent compilation cache, so that a new process skips tracing and lowering as well as XLA.

    @traced.jit(static_argnames="config")
    def solve(robot, p, R, q0, q_prev, weights, config): ...

JAX's persistent cache keeps compiled executables, but every process still traces each function
to a jaxpr and lowers it to StableHLO before it can look the executable up: seconds for a
Levenberg-Marquardt loop over a 7-joint arm. Here a call is keyed by the function, the repr of
its static arguments, the pytree structure and the shapes and dtypes of its array arguments, the
source of osvp_jax and kinematics, the JAX version, the JAX options that change a trace (x64,
matmul precision, dtype promotion) and the backend. The first call with a key
exports the function (`jax.export.export`) and writes the serialized program to
`<compilation cache dir>/exported/`; later calls, in this process or a new one, deserialize it and
run it through `jax.jit(exported.call)`, whose executable then comes from the persistent cache.
Without a cache folder the exported program lives in memory only. Every call of a wrapped function
runs the exported program, with or without the folder, so cached and uncached runs give
bit-identical results.

A call inside another trace is inlined as by jax.jit. A call whose key cannot be written down
stably (a static argument or pytree node whose repr holds a memory address, e.g. a closure) or
whose function cannot be exported runs through plain jax.jit. `named(obj, name)` gives such a static
argument (e.g. an optax optimizer) a stable name.
"""

from __future__ import annotations

import collections
import functools
import hashlib
import inspect
import os
import pickle
import re
import tempfile
import warnings
from pathlib import Path

import jax

SUBFOLDER = "exported"  # inside JAX's compilation cache folder
PACKAGES = ("osvp_jax", "kinematics")  # their sources are part of every key
_ADDRESS = re.compile(r" at 0x[0-9a-fA-F]+")  # a repr that differs between processes
_NAMES: dict[int, tuple[object, str]] = {}  # id(obj) -> (obj, its stable name); obj kept alive
_PROGRAMS: dict[str, tuple | None] = {}  # key -> (jitted exported call, out_tree), or None: use plain jit
STATS = collections.Counter()  # programs "exported", "loaded" from disk, "unexported"; calls "unkeyed"


class _Unkeyable(Exception):
    """The call's key would differ between processes."""


def named(obj, name: str):
    """Key the static argument `obj` by `name` (e.g. a module-level optax optimizer, whose repr holds
    function addresses). Returns obj."""
    _NAMES[id(obj)] = (obj, name)
    return obj


@functools.cache
def _source_hash() -> str:
    root = Path(__file__).resolve().parent.parent
    h = hashlib.sha256(f"{jax.__version__} {jax.lib.__version__}".encode())
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*")):
            if path.suffix in (".py", ".xml", ".json") and path.is_file():
                h.update(str(path.relative_to(root)).encode())
                h.update(path.read_bytes())
    return h.hexdigest()


def _static_key(value) -> str:
    """A string that names `value` the same way in every process (_Unkeyable if there is none)."""
    hit = _NAMES.get(id(value))
    if hit is not None and hit[0] is value:
        return hit[1]
    if inspect.isfunction(value):  # a module-level function is its name; a closure is not keyable
        if value.__closure__ is not None or "<locals>" in value.__qualname__:
            raise _Unkeyable(value.__qualname__)
        return f"{value.__module__}.{value.__qualname__}"
    text = repr(value)
    if _ADDRESS.search(text):
        raise _Unkeyable(text)
    return text


def committed(tree):
    """`tree` with every array leaf committed to the default device (numbers and NumPy arrays moved
    there). An exported call compiles anew when its inputs' placement changes (committed or not), and
    its outputs are committed; so are a plain jit's outputs from committed inputs. State that starts
    uncommitted and later holds such outputs would otherwise compile its consumers twice."""
    device = jax.config.jax_default_device or jax.devices()[0]
    if isinstance(device, str):  # a platform name
        device = jax.devices(device)[0]
    return jax.tree.map(lambda x: x if isinstance(x, jax.Array) and x.committed else jax.device_put(x, device), tree)


def stable_key(value) -> str | None:
    """The name under which `value` keys a traced program in every process, or None if it has none."""
    try:
        return _static_key(value)
    except _Unkeyable:
        return None


def _tree_key(tree) -> str:
    """The pytree structure `tree` as a string: node types, their static data, children."""
    data = tree.node_data()
    if data is None:
        return "*"
    kind, aux = data
    children = ",".join(_tree_key(c) for c in tree.children())
    return f"{kind.__module__}.{kind.__qualname__}[{_static_key(aux)}]({children})"


def _folder() -> Path | None:
    if not jax.config.jax_enable_compilation_cache:
        return None
    base = jax.config.jax_compilation_cache_dir
    return Path(base) / SUBFOLDER if base else None


def _write(path: Path, data: bytes) -> None:
    """Atomically (a worker beside this one may write the same key); a failure only warns."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-")
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except OSError as err:
        warnings.warn(f"traced.jit: could not write {path} ({err}); the next process traces again", stacklevel=3)


class _Jit:
    """The callable that `jit` returns (see the module docstring)."""

    def __init__(self, fun, static_argnames=(), donate_argnames=(), key: tuple = ()):
        self.fun, self.key = fun, tuple(key)
        self.static_argnames = (static_argnames,) if isinstance(static_argnames, str) else tuple(static_argnames)
        self.donate_argnames = (donate_argnames,) if isinstance(donate_argnames, str) else tuple(donate_argnames)
        self.signature = inspect.signature(fun)
        self.plain = jax.jit(fun, static_argnames=self.static_argnames, donate_argnames=self.donate_argnames)
        self.keys: set[str] = set()  # the keys of this function's calls (their programs are in _PROGRAMS)
        self.used_plain = False  # whether a call went through self.plain
        functools.update_wrapper(self, fun)

    def _cache_size(self) -> int:
        """Distinct programs (exported and plain), as jax.jit's _cache_size counts compilations."""
        exported = sum(1 for k in self.keys if _PROGRAMS.get(k) is not None)
        return exported + (self.plain._cache_size() if self.used_plain else 0)

    def __call__(self, *args, **kwargs):
        bound = self.signature.bind(*args, **kwargs)
        bound.apply_defaults()
        statics = {k: v for k, v in bound.arguments.items() if k in self.static_argnames}
        dynamic = [(k, v) for k, v in bound.arguments.items() if k not in self.static_argnames]
        flat = [jax.tree_util.tree_flatten(v) for _, v in dynamic]
        leaves = [leaf for lv, _ in flat for leaf in lv]
        if any(isinstance(x, jax.core.Tracer) for x in leaves):  # called inside another trace: inline it
            return self._plain(args, kwargs)
        try:
            key = self._key(statics, dynamic, flat, leaves)
        except _Unkeyable:
            STATS["unkeyed"] += 1
            return self._plain(args, kwargs)
        if key not in _PROGRAMS:  # another instance (e.g. a second replanner of one config) may have made it
            _PROGRAMS[key] = self._load_or_export(key, statics, dynamic, flat, leaves)
        self.keys.add(key)
        entry = _PROGRAMS[key]
        if entry is None:
            return self._plain(args, kwargs)
        call, out_tree = entry
        return jax.tree_util.tree_unflatten(out_tree, call(*committed(leaves)))

    def _plain(self, args, kwargs):
        self.used_plain = True
        return self.plain(*args, **kwargs)

    def _key(self, statics, dynamic, flat, leaves) -> str:
        parts = [self.fun.__module__, self.fun.__qualname__, _source_hash(), jax.default_backend()]
        parts += [_static_key(v) for v in self.key]
        c = jax.config
        parts.append(f"{c.jax_enable_x64} {c.jax_default_matmul_precision} {c.jax_numpy_dtype_promotion}")
        parts += [f"{k}={_static_key(v)}" for k, v in sorted(statics.items())]
        parts += [f"{name}:{_tree_key(tree)}" for (name, _), (_, tree) in zip(dynamic, flat, strict=True)]
        for leaf in leaves:
            aval = jax.typeof(leaf)
            parts.append(f"{aval.str_short()}{'w' if getattr(aval, 'weak_type', False) else ''}")
        return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:32]

    def _donated(self, dynamic, flat) -> tuple[int, ...]:
        index, out = 0, []
        for (name, _), (lv, _) in zip(dynamic, flat, strict=True):
            if name in self.donate_argnames:
                out += range(index, index + len(lv))
            index += len(lv)
        return tuple(out)

    def _load_or_export(self, key, statics, dynamic, flat, leaves):
        from jax import export

        folder = _folder()
        stem = re.sub(r"[^A-Za-z0-9_]+", "_", self.fun.__qualname__).strip("_")
        path = None if folder is None else folder / f"{stem}-{key}.bin"
        exported = out_tree = None
        if path is not None and path.is_file():
            try:
                out_tree, blob = pickle.loads(path.read_bytes())
                exported = export.deserialize(blob)
                STATS["loaded"] += 1
            except Exception as err:  # a truncated or stale file: export again and overwrite it
                warnings.warn(f"traced.jit: ignoring unreadable {path} ({err})", stacklevel=3)
                exported = None
        if exported is None:
            trees = [tree for _, tree in flat]
            sizes = [len(lv) for lv, _ in flat]
            names = [name for name, _ in dynamic]
            box = []

            def flat_fun(*leaves_in):
                values, i = {}, 0
                for name, tree, n in zip(names, trees, sizes, strict=True):
                    values[name] = jax.tree_util.tree_unflatten(tree, leaves_in[i : i + n])
                    i += n
                out, tree = jax.tree_util.tree_flatten(self.fun(**values, **statics))
                box.append(tree)
                return out

            flat_fun.__name__ = self.fun.__name__
            try:
                exported = export.export(jax.jit(flat_fun))(*leaves)
            except Exception as err:  # e.g. a host callback, which jax.export cannot serialize
                warnings.warn(f"traced.jit: {self.fun.__qualname__} runs unexported ({err})", stacklevel=3)
                STATS["unexported"] += 1
                return None
            out_tree, blob = box[-1], exported.serialize()
            STATS["exported"] += 1
            if path is not None:
                _write(path, pickle.dumps((out_tree, blob)))
            exported = export.deserialize(blob)  # run what a later process reads (its outputs are not weakly typed)

        def call(*leaves_in):
            return exported.call(*leaves_in)

        call.__name__ = self.fun.__name__
        return jax.jit(call, donate_argnums=self._donated(dynamic, flat)), out_tree


def jit(fun=None, *, static_argnames=(), donate_argnames=(), key: tuple = ()):
    """jax.jit(fun, static_argnames=..., donate_argnames=...) whose traced program persists (module
    docstring). Arguments are passed by name to `fun`, so it must not take *args. `key`: the values
    a closure's program also depends on (e.g. the config it was built from), keyed like static
    arguments (one without a stable name sends the calls through plain jax.jit)."""
    if fun is None:
        return functools.partial(jit, static_argnames=static_argnames, donate_argnames=donate_argnames, key=key)
    return _Jit(fun, static_argnames, donate_argnames, key)


__all__ = ["committed", "jit", "named", "stable_key"]
