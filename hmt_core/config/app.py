"""Hydra glue shared by every `python -m hmt_core.<verb>` app, and the apps' one error path.

- `HmtSearchPathPlugin` appends every loaded plugin's config folder (hook ``hmt_config_dirs``), so
  ``model=srn_zone5`` finds YAML shipped by a plugin package. It is registered with Hydra
  with Hydra once, by `hmt_core.config` (no namespace-package scanning needed).
- `hydra_app(config_name, check_schema=..., forwards=...)` is the decorator every app uses: Hydra main
  + one-line errors (docs/errors.md). A plain run (overrides only, no ``-m``/``--cfg``/``--help``...)
  is composed first through the compose API, so Hydra's own composition errors (an unknown key, an
  unknown config group option, a malformed override) and the type errors of the app's keys
  (`schema.check_app`) end in one ``error:`` line and exit 2 before anything is written. Hydra runs with
  ``HYDRA_FULL_ERROR=1`` so what it raises in the other modes reaches the same translation
  (`app_errors`) instead of its multi-line report. When a plain run fails with exit 2, the files Hydra
  itself wrote for it (``.hydra/``, ``<job>.log``) are removed again with the folders they made.
  ``check_schema=True`` (train) checks the command line's ``trainer.``/``data.``/... keys against the
  training schema first, so a mistyped key is one line and exit 2. An app that forwards such keys to the
  training configs it composes (the demo, the data-efficiency study), or reads them from an experiment
  bundle (evaluate), names those sections in `forwards`: they are checked the same way and set whether
  or not the app's own YAML holds the key (``trainer.ema_epochs=2`` acts as ``++trainer.ema_epochs=2``).
- `compose(config_name, overrides)` is the same composition for tests and library code.
"""
from __future__ import annotations

import contextlib
import difflib
import functools
import logging
import os
import re
import sys
from pathlib import Path

import hydra
from hydra.core.config_search_path import ConfigSearchPath
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.core.plugins import Plugins
from hydra.errors import ConfigCompositionException, HydraException, MissingConfigException, OverrideParseException
from hydra.plugins.search_path_plugin import SearchPathPlugin
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import ConfigAttributeError, ConfigKeyError, MissingMandatoryValue, OmegaConfBaseException

from hmt_core.errors import EXIT_BAD_INPUT, ConfigError, HmtError, cli_errors, one_line
from hmt_core.plugins import ENV_VAR, configure_from_cfg, get_manager

from .paths import CONF_DIR, VERSION_BASE
from .schema import check_app, check_overrides, validate


class HmtSearchPathPlugin(SearchPathPlugin):
    def manipulate_search_path(self, search_path: ConfigSearchPath) -> None:
        for d in get_manager().config_dirs():
            search_path.append(provider="hmt-plugin", path=f"file://{Path(d).resolve()}")


def register_search_path() -> None:
    """Register `HmtSearchPathPlugin` with Hydra; idempotent."""
    if HmtSearchPathPlugin not in Plugins.instance().discover(SearchPathPlugin):
        Plugins.instance().register(HmtSearchPathPlugin)


def forward_overrides(args: list[str], sections: tuple[str, ...]) -> list[str]:
    """`args` with each plain ``<section>.key=value`` override (section among `sections`) made a force-add
    (``++``), after checking every one against the training schema (ConfigError on an unknown key).
    Other arguments, and ``+``/``++``/``~`` ones, pass unchanged."""
    check_overrides(args)
    out = []
    for a in args:
        head = a.split("=", 1)[0]
        if "=" in a and "." in head and head.split(".", 1)[0] in sections:
            a = "++" + a
        out.append(a)
    return out


def _quoted(text: str) -> str | None:
    m = re.search(r"'([^']+)'", text)
    return m.group(1) if m else None


def _parse_error_override(e: OverrideParseException, args: list[str]) -> str:
    if getattr(e, "override", None):
        return str(e.override)
    for a in args:
        try:
            OverridesParser.create().parse_override(a)
        except Exception:  # noqa: BLE001 - any failure to parse names the culprit
            return a
    return "override"


def translate(e: BaseException, args: list[str] | None = None) -> HmtError | None:
    """Hydra's and OmegaConf's errors as a one-line ConfigError naming the key or the override; None for
    anything else."""
    args = list(args or [])
    if isinstance(e, HmtError):
        return e
    if isinstance(e, MissingConfigException):
        missing = str(e.missing_cfg_file or _quoted(str(e)) or "config")
        if e.options is not None and "/" in missing:
            group, option = missing.rsplit("/", 1)
            available = (f"available: {', '.join(e.options)}" if e.options else
                         "the group has no options here: is the plugin that provides them loaded?")
            return ConfigError(f"{group}={option}: no such option of config group {group!r} ({available})")
        return ConfigError(f"{missing}: no such config ({one_line(str(e).split('Config search path')[0])})")
    if isinstance(e, OverrideParseException):
        first = str(e).splitlines()[0] if str(e) else "malformed"
        return ConfigError(f"{_parse_error_override(e, args)}: cannot parse this override ({first}; "
                           "key=value, key=[a,b], key='a string')")
    if isinstance(e, ConfigCompositionException):
        cause, text = e.__cause__, str(e)
        if isinstance(cause, (ConfigKeyError, ConfigAttributeError)) and getattr(cause, "full_key", None):
            key = str(cause.full_key)
            parent = getattr(cause, "parent_node", None)
            known = [str(k) for k in parent.keys() if k != "hydra"] if isinstance(parent, DictConfig) else []
            close = difflib.get_close_matches(key.rsplit(".", 1)[-1], known, n=1, cutoff=0.5)
            hint = f"did you mean {close[0]!r}? " if close else ""
            return ConfigError(f"{key}: unknown key ({hint}allowed: {', '.join(known)})" if known else
                               f"{key}: unknown key")
        if text.startswith("Could not append to config"):
            key = _quoted(text)
            return ConfigError(f"{key}: already in the config (set it with {key}=..., or ++{key}=... either way)")
        if text.startswith("Could not delete from config"):
            return ConfigError(f"{_quoted(text)}: not in the config, nothing to delete")
        if text.startswith("Ambiguous value for argument"):
            return ConfigError(f"{_quoted(text)}: ambiguous value (a list: key=[a,b]; a string: key='a,b'; "
                               "a sweep: add -m)")
        key = (getattr(cause, "full_key", None) if isinstance(cause, OmegaConfBaseException) else None) or _quoted(text)
        problem = one_line(text) + (f" ({one_line(str(cause).splitlines()[0])})" if cause is not None else "")
        return ConfigError(f"{key}: {problem}" if key else problem)
    if isinstance(e, HydraException):
        return ConfigError(one_line(e))
    if isinstance(e, OmegaConfBaseException):
        key = getattr(e, "full_key", None) or getattr(e, "key", None)
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        if isinstance(e, MissingMandatoryValue) and key:
            return ConfigError(f"{key}: missing value (set {key}=...)")
        return ConfigError(f"{key}: {first}" if key else first)
    return None


@contextlib.contextmanager
def app_errors(args: list[str] | None = None):
    """`cli_errors` for an app: HmtError, OSError, and Hydra's and OmegaConf's errors (`translate`)
    end in one ``error:`` line and exit 2."""
    with cli_errors():
        try:
            yield
        except (HmtError, HydraException, OmegaConfBaseException) as e:
            err = translate(e, args)
            if err is e:
                raise
            raise err from None


_HYDRA_FLAGS_WITHOUT_RUN = ("-h", "--help", "--hydra-help", "-c", "--cfg", "-i", "--info", "--shell-completion",
                            "--version", "-m", "--multirun", "-cp", "--config-path", "-cn", "--config-name",
                            "-cd", "--config-dir", "--experimental-rerun", "-p", "--package", "--resolve")


def _precompose(config_name: str, args: list[str], check_schema: bool, forwards: tuple[str, ...]) -> Path | None:
    """Compose a plain run's config as Hydra will and check it (one line for any error). Returns the
    deepest folder above the run's output folder that exists already (None when unknown)."""
    try:
        cfg = compose(config_name, args, return_hydra_config=True)
    except (HmtError, HydraException, OmegaConfBaseException):
        raise
    except (ValueError, TypeError, KeyError) as e:  # Hydra's own checks of an override's value
        raise ConfigError(f"{' '.join(args)}: {one_line(e)}") from None
    root = None
    with contextlib.suppress(Exception):
        run_dir = Path(str(cfg.hydra.run.dir)).absolute()
        root = next(p for p in (run_dir, *run_dir.parents) if p.exists())
    app_cfg = OmegaConf.masked_copy(cfg, [k for k in cfg if k != "hydra"])
    check_app(config_name, app_cfg, forwards)
    if check_schema:
        validate(app_cfg)
    return root


def _remove_hydra_outputs(root: Path) -> None:
    """After a failed plain run: remove the files Hydra wrote for it (``.hydra/``, the job's log file) and
    the folders below `root` that are empty then. Anything the app wrote stays."""
    with contextlib.suppress(Exception):
        hc = HydraConfig.get()
        out = Path(str(hc.runtime.output_dir)).absolute()
        if out == root or root not in out.parents:
            return  # the run's folder existed before this run
        files = []
        if hc.output_subdir is not None:
            files += [out / str(hc.output_subdir) / n for n in ("config.yaml", "hydra.yaml", "overrides.yaml")]
        for h in (hc.job_logging or {}).get("handlers", {}).values():
            if h.get("filename"):
                files.append(Path(str(h.filename)).absolute())
        targets = {str(f) for f in files}
        for logger in (logging.getLogger(), *[logging.getLogger(n) for n in logging.root.manager.loggerDict]):
            for h in list(getattr(logger, "handlers", [])):
                if isinstance(h, logging.FileHandler) and h.baseFilename in targets:
                    h.close()
                    logger.removeHandler(h)
        for f in files:
            with contextlib.suppress(FileNotFoundError):
                f.unlink()
        dirs = [out / str(hc.output_subdir)] if hc.output_subdir is not None else []
        dirs += [p for p in (out, *out.parents) if root in p.parents]
        for d in dirs:
            with contextlib.suppress(OSError):
                d.rmdir()  # only when empty


@contextlib.contextmanager
def _hydra_full_error():
    """Let Hydra raise what it would print as a multi-line report (so `app_errors` can translate it)."""
    old = os.environ.get("HYDRA_FULL_ERROR")
    os.environ["HYDRA_FULL_ERROR"] = "1"
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("HYDRA_FULL_ERROR", None)
        else:
            os.environ["HYDRA_FULL_ERROR"] = old


def hydra_app(config_name: str, check_schema: bool = False, forwards: tuple[str, ...] = ()):
    """Decorator: a Hydra main over hmt's config folder whose bad input ends in one line, exit 2.
    `check_schema`: check the command line's schema keys first (`schema.check_overrides`) and the whole
    training config (`schema.validate`); `forwards`: also the config sections whose keys the app passes
    on to training configs (`forward_overrides`, which checks them too). Every app's own keys are checked
    against its schema (`schema.APP_SCHEMAS`)."""

    def deco(fn):
        state: dict = {"root": None}

        @functools.wraps(fn)
        def task(cfg):
            try:
                with app_errors():
                    configure_from_cfg(cfg)
                    check_app(config_name, cfg, forwards)
                    return fn(cfg)
            except SystemExit as e:
                if e.code == EXIT_BAD_INPUT and state["root"] is not None:
                    _remove_hydra_outputs(state["root"])
                raise

        hydra_main = hydra.main(version_base=VERSION_BASE, config_path=str(CONF_DIR), config_name=config_name)(task)

        @functools.wraps(fn)
        def entry(*args, **kwargs):
            # `plugins=...` on the command line must act before Hydra builds its search path
            # (plugin config folders), so it is applied to the environment first.
            for arg in sys.argv[1:]:
                if arg.startswith("plugins=") and arg.split("=", 1)[1] not in ("", "null"):
                    os.environ[ENV_VAR] = arg.split("=", 1)[1].strip("[]'\"")
            state["root"] = None
            argv = sys.argv[1:]
            with app_errors(argv):
                if check_schema or forwards:
                    sys.argv[1:] = argv = forward_overrides(argv, forwards)
                plain = not any(a.split("=", 1)[0] in _HYDRA_FLAGS_WITHOUT_RUN or a.startswith("-") for a in argv)
                if plain and not GlobalHydra.instance().is_initialized():
                    state["root"] = _precompose(config_name, argv, check_schema, forwards)
            with app_errors(argv), _hydra_full_error():
                return hydra_main(*args, **kwargs)

        return entry

    return deco


def compose(config_name: str, overrides: list[str] | None = None, return_hydra_config: bool = False):
    """Compose a config exactly as the app would (for tests and library code)."""
    from hydra import compose as _compose
    from hydra import initialize_config_dir

    if GlobalHydra.instance().is_initialized():  # inside a running app (the demo composes train configs)
        return _compose(config_name, overrides=overrides or [], return_hydra_config=return_hydra_config)
    with initialize_config_dir(version_base=VERSION_BASE, config_dir=str(CONF_DIR)):
        return _compose(config_name, overrides=overrides or [], return_hydra_config=return_hydra_config)
