"""Starting a policy from separately pretrained towers: the training config's `init_towers`.

`config.init_towers.<name>` = an evojax checkpoint directory, or a run's workdir (its final/, as
`checkpoint.resolve` reads it), whose params tree holds that tower at the same path as the policy's
(`TOWERS`). Any evojax checkpoint of the same preset is a source: the pretraining runs save the full
EvoDepth model with the trained tower inside (`checkpoint.Checkpoint.save`). After the normal init
(random, or `init_from`), `restore_towers` replaces each named tower's subtree of the params with
the checkpoint's, restored alone (orbax partial restore) into the target params' shardings and
dtypes; `check_towers` (the trainer calls it before the init) checks every source first, and
`load_towers` does both.
A tower whose subtree differs in paths or shapes (pretrained at another preset or image size) is an
error naming the checkpoint, the tower and the first mismatching keys and shapes.

`TOWERS` is imported by the config check (before anything is built): orbax and evojax.checkpoint
are imported where they are used.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from typing import Any

import jax

from evojax.params import reading


@dataclasses.dataclass(frozen=True)
class Tower:
    path: tuple[str, ...]  # its subtree in the params tree (keys of nested dicts)
    config: tuple[str, ...]  # its config in an EvoDepthConfig (attributes)

    @property
    def prefix(self) -> str:
        return "/".join(self.path)


# name (the key of config.init_towers) -> where the tower lives
TOWERS: dict[str, Tower] = {
    "vision": Tower(path=("vlm", "vision"), config=("backbone", "vision")),  # InternViT + mlp1
    "idem": Tower(path=("idem",), config=("idem",)),  # the DA3 depth encoder
}

# config fields that change neither what the weights mean nor their shapes (hints skip them)
_RUNTIME_FIELDS = frozenset(
    {"dtype", "param_dtype", "remat", "attention_impl", "seq_pad_to", "drop_path_rate"}
)
MAX_LISTED = 8  # mismatching keys listed per tower


def requested(spec: Mapping[str, Any] | None) -> dict[str, str]:
    """The non-empty entries of `config.init_towers`, in TOWERS' order; unknown names raise."""
    spec = dict(spec or {})
    unknown = sorted(set(spec) - set(TOWERS))
    if unknown:
        raise ValueError(
            f"config.init_towers: unknown tower(s) {unknown} (towers: {', '.join(TOWERS)})"
        )
    return {name: str(spec[name]) for name in TOWERS if spec.get(name)}


def _flat(tree, prefix: str) -> dict[str, Any]:
    """{'a/b/c': leaf} of a nested mapping, each key prefixed with `prefix/`."""
    out = {}
    if isinstance(tree, Mapping):
        for k, v in tree.items():
            out.update(_flat(v, f"{prefix}/{k}" if prefix else str(k)))
    else:
        out[prefix] = tree
    return out


def _subtree(tree, path: tuple[str, ...]):
    for k in path:
        if not isinstance(tree, Mapping) or k not in tree:
            return None
        tree = tree[k]
    return tree


def _stored_params(params_dir: str) -> Mapping:
    import orbax.checkpoint as ocp

    with reading(params_dir), ocp.StandardCheckpointer() as ck:
        stored = ck.metadata(params_dir)
    stored = getattr(stored, "item_metadata", stored)
    if not isinstance(stored, Mapping) and hasattr(stored, "tree"):
        stored = stored.tree
    return stored.get("params", {}) if isinstance(stored, Mapping) else {}


def _config_hint(name: str, directory: str, model_cfg) -> list[str]:
    """Lines naming the tower-config fields where the checkpoint's model_config.json differs from
    this run's (empty when it is absent, unreadable or the same)."""
    from evojax import checkpoint  # lazy: orbax, kept out of the config check (module docstring)

    if model_cfg is None:
        return []
    try:
        theirs = checkpoint.load_config(os.path.join(directory, checkpoint.MODEL_CONFIG))
    except (OSError, ValueError, TypeError):
        return []
    mine_t, theirs_t = model_cfg, theirs
    for attr in TOWERS[name].config:
        mine_t, theirs_t = getattr(mine_t, attr), getattr(theirs_t, attr)
    diffs = [
        f"{f.name} {getattr(theirs_t, f.name)!r} vs {getattr(mine_t, f.name)!r}"
        for f in dataclasses.fields(mine_t)
        if f.name not in _RUNTIME_FIELDS
        and hasattr(theirs_t, f.name)
        and getattr(theirs_t, f.name) != getattr(mine_t, f.name)
    ]
    return [f"its {name} config differs (checkpoint vs run): " + ", ".join(diffs)] if diffs else []


def tower_problems(name: str, directory: str, params, model_cfg=None, stored=None) -> list[str]:
    """Why the checkpoint `directory` cannot give this run's `name` tower (empty: it can): the first
    paths missing, unexpected or of another shape under the tower's prefix. `params`: the run's
    params (arrays or ShapeDtypeStructs); `stored`: the checkpoint's params metadata, if read
    already."""
    from evojax import checkpoint  # lazy: orbax, kept out of the config check (module docstring)

    tower = TOWERS[name]
    params_dir = os.path.join(directory, checkpoint.PARAMS)
    wanted_tree = _subtree(params, tower.path)
    if wanted_tree is None:
        return [f"this run's model has no {tower.prefix}/ params (config.model.use_depth False?)"]
    if stored is None:
        stored = _stored_params(params_dir)
    stored_tree = _subtree(stored, tower.path)
    if stored_tree is None:
        return [f"{params_dir} holds no {tower.prefix}/ params"] + _config_hint(
            name, directory, model_cfg
        )
    shape = lambda x: tuple(getattr(x, "shape", ()))
    wanted = {k: shape(v) for k, v in _flat(wanted_tree, tower.prefix).items()}
    held = {k: shape(v) for k, v in _flat(stored_tree, tower.prefix).items()}
    missing = sorted(set(wanted) - set(held))
    extra = sorted(set(held) - set(wanted))
    wrong = sorted(k for k in set(wanted) & set(held) if wanted[k] != held[k])
    if not (missing or extra or wrong):
        return []
    lines = [
        f"{params_dir}: its {tower.prefix}/ params do not match this run's ({len(missing)} "
        f"missing, {len(extra)} unexpected, {len(wrong)} of another shape)"
    ]
    lines += [f"  shape: {k} checkpoint {held[k]} vs model {wanted[k]}" for k in wrong[:MAX_LISTED]]
    lines += [f"  missing: {k} {wanted[k]}" for k in missing[:MAX_LISTED]]
    lines += [f"  unexpected: {k} {held[k]}" for k in extra[:MAX_LISTED]]
    return lines + [f"  {h}" for h in _config_hint(name, directory, model_cfg)]


def check_towers(spec, params, model_cfg=None) -> dict[str, str]:
    """{tower: checkpoint directory} of `config.init_towers`, every source checked against `params`
    (the run's params or their shapes) first; ValueError naming each tower's problems."""
    from evojax import checkpoint  # lazy: orbax, kept out of the config check (module docstring)

    sources, problems, stored = {}, [], {}
    for name, path in requested(spec).items():
        try:
            directory = checkpoint.resolve(path)
        except FileNotFoundError as e:
            problems.append(f"config.init_towers.{name} = {path!r}: {e}")
            continue
        if directory not in stored:  # one metadata read per checkpoint
            stored[directory] = _stored_params(os.path.join(directory, checkpoint.PARAMS))
        found = tower_problems(name, directory, params, model_cfg, stored[directory])
        if found:
            problems.append(
                f"config.init_towers.{name} = {path!r}: cannot load the {name} tower "
                f"({TOWERS[name].prefix}/):\n  " + "\n  ".join(found)
            )
        sources[name] = directory
    if problems:
        raise ValueError("\n".join(problems))
    return sources


def config_warnings(sources: Mapping[str, str], model_cfg) -> list[str]:
    """Towers whose checkpoint's model config differs from this run's in fields that do not change
    shapes (the weights load, but were trained for another architecture or input)."""
    return [
        f"init_towers.{name}: {directory}: {line}"
        for name, directory in sources.items()
        for line in _config_hint(name, directory, model_cfg)
    ]


def _nest(path: tuple[str, ...], value) -> dict:
    for k in reversed(path):
        value = {k: value}
    return value


def _replace(tree: Mapping, path: tuple[str, ...], value) -> dict:
    out = dict(tree)
    out[path[0]] = value if len(path) == 1 else _replace(tree[path[0]], path[1:], value)
    return out


def restore_towers(sources: Mapping[str, str], params) -> dict:
    """`params` with each tower of `sources` ({tower: checkpoint directory}, as `check_towers`
    returns them) replaced by the checkpoint's subtree, restored alone into the shardings and dtypes
    of the tower's leaves in `params`."""
    import orbax.checkpoint as ocp

    from evojax import checkpoint  # lazy: orbax, kept out of the config check (module docstring)

    for name, directory in sources.items():
        path = TOWERS[name].path
        target = jax.tree_util.tree_map(
            lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding),
            _subtree(params, path),
        )
        item = {"params": _nest(path, target)}
        params_dir = os.path.join(directory, checkpoint.PARAMS)
        with reading(params_dir), ocp.PyTreeCheckpointer() as ck:
            restored = ck.restore(
                params_dir,
                args=ocp.args.PyTreeRestore(
                    item=item,
                    restore_args=ocp.checkpoint_utils.construct_restore_args(item),
                    partial_restore=True,  # the tower's arrays only
                ),
            )
        params = _replace(params, path, _subtree(restored["params"], path))
    return params


def load_towers(spec, params, model_cfg=None) -> tuple[dict, dict[str, str]]:
    """`check_towers` then `restore_towers`: -> (the params with the towers of `config.init_towers`
    replaced, {tower: checkpoint directory})."""
    sources = check_towers(spec, params, model_cfg)
    return restore_towers(sources, params), sources
