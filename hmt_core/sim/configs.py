"""Simulator config files by name or path: ``conf/sim/<kind>/<name>.yaml`` (hmt's own or a plugin's)."""
from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path

from hmt_core import config
from hmt_core.errors import ConfigError


def search_dirs(kind: str) -> list[Path]:
    """Folders holding ``<kind>`` configs (track, vehicle, camera): hmt's then every plugin's."""
    return config.search_dirs(f"sim/{kind}")


def bundled(kind: str) -> list[str]:
    return sorted({p.stem for d in search_dirs(kind) if d.is_dir() for p in d.glob("*.yaml")})


def find_file(kind: str, name_or_path: str | Path) -> Path:
    """A bundled name or a path to a YAML file -> the file; one ConfigError line when there is none."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or len(p.parts) > 1:
        if not p.is_file():
            raise ConfigError(f"no such {kind} file", path=p)
        return p
    for d in search_dirs(kind):
        f = d / f"{name_or_path}.yaml"
        if f.is_file():
            return f
    raise ConfigError(f"no {kind} named {str(name_or_path)!r} (bundled: {bundled(kind)}; or give a path to a YAML file)")


def read_yaml(path: Path):
    """Parse a YAML file; a syntax error is one ConfigError line with the file and line."""
    import yaml

    try:
        text = Path(path).read_text()
    except OSError as e:
        raise ConfigError(f"cannot read ({e.strerror})", path=path) from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise ConfigError(f"not valid YAML{where}: {problem}", path=path) from None


def load(kind: str, spec) -> tuple[dict, str]:
    """(mapping, source) from a name, a path, or an already-loaded mapping (e.g. a Hydra node)."""
    if isinstance(spec, Mapping) or hasattr(spec, "items"):
        try:
            from omegaconf import DictConfig, OmegaConf

            if isinstance(spec, DictConfig):
                spec = OmegaConf.to_container(spec, resolve=True)
        except ImportError:  # pragma: no cover
            pass
        d = dict(spec)
        return d, str(d.get("name", f"<{kind} config>"))
    path = find_file(kind, spec)
    data = read_yaml(path)
    if not isinstance(data, dict):
        raise ConfigError(f"a {kind} file must be a YAML mapping, got {type(data).__name__}", path=path)
    return data, str(path)


def number(d: Mapping, key: str, source: str, default=None, positive: bool = True, *, low: float | None = None,
           high: float | None = None, where: str = "") -> float:
    """d[key] as a float: one ConfigError line naming the file and key when it is missing, not a number,
    not finite (inf, nan), not > 0 (`positive`), or outside [`low`, `high`] (either bound optional)."""
    if key not in d:
        if default is not None:
            return float(default)
        raise ConfigError(f"{where}missing key {key!r}", path=source)
    return check_number(d[key], key, source, positive=positive, low=low, high=high, where=where)


def check_number(v, key: str, source: str | None = None, positive: bool = True, *, low: float | None = None,
                 high: float | None = None, where: str = "", unit: str = "") -> float:
    """`v` as a finite float within range, or one ConfigError line naming `source` (file) and `key`."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        hint = ""
        if isinstance(v, str):
            try:
                float(v)
                hint = " (YAML reads 1e9 as text: write 1.0e+9)"
            except ValueError:
                pass
        raise ConfigError(f"{where}{key!r} must be a number, got {v!r}{hint}", path=source)
    v = float(v)
    u = f" {unit}" if unit else ""
    if not math.isfinite(v):
        raise ConfigError(f"{where}{key!r} must be a finite number, got {v!r}", path=source)
    if positive and not v > 0:
        raise ConfigError(f"{where}{key!r} must be > 0, got {v!r}", path=source)
    if (low is not None and v < low) or (high is not None and v > high):
        rng = (f"between {low:g} and {high:g}{u}" if low is not None and high is not None
               else f">= {low:g}{u}" if low is not None else f"<= {high:g}{u}")
        raise ConfigError(f"{where}{key!r} must be {rng}, got {v:g}", path=source)
    return v
