"""The command-line conventions every ``ldmg`` command follows.

A user error (a bad flag value, a missing or damaged file) is one line on stderr,
``ldmg CMD: error: ...``, and exit status 2; a config's own validation message (it names the
field and the allowed range) is that line. Programming errors keep their traceback.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from typing import Any

# What a bad input raises: a bad value (ValueError, KeyError), a file that is missing,
# unreadable or unwritable (OSError: PermissionError, IsADirectoryError, ...), a JSON file
# nested too deeply to read (RecursionError) or a size too large to hold (MemoryError).
USER_ERRORS: tuple[type[BaseException], ...] = (
    ValueError,
    KeyError,
    OSError,
    RecursionError,
    MemoryError,
)
DEBUG_FLAG = "--debug"


class CliError(ValueError):
    """A user error raised by a command; printed as one line (exit status 2)."""


def error_line(prog: str, err: BaseException) -> str:
    """The one line printed for ``err``."""
    if isinstance(err, RecursionError):
        msg = f"input nested too deeply to read ({err})"
    elif isinstance(err, MemoryError):
        msg = f"not enough memory for the sizes asked for ({err or 'MemoryError'})"
    elif isinstance(err, OSError) and err.filename is not None and err.strerror:
        msg = f"{err.filename}: {err.strerror}"
    else:
        msg = str(err.args[0]) if isinstance(err, KeyError) and err.args else str(err)
    msg = " ".join(msg.split()) if msg.strip() else type(err).__name__
    return f"{prog}: error: {msg}"


def run_command(prog: str, main: Callable[..., Any], *args: Any, debug: bool = False) -> int:
    """Call ``main(*args)``; user errors become one line on stderr and status 2 (``debug``:
    with their traceback first); Ctrl-C is one line and status 130."""
    try:
        return int(main(*args) or 0)
    except USER_ERRORS as err:
        if debug:
            import traceback

            traceback.print_exc()
        print(error_line(prog, err), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        if debug:
            import traceback

            traceback.print_exc()
        print(f"{prog}: interrupted (finished work is kept; rerun to resume)", file=sys.stderr)
        return 130


# --- Commands generated from typed configs (tyro) -------------------------------------------
# A command declares its options once, as a (frozen, validated) dataclass; its flags, help
# text (from the fields' comments and docstrings) and defaults come from that declaration.
# ``--config FILE.json`` supplies any of the fields (nested the way the dataclasses nest);
# flags given as well override the file. See docs/cli.md.


def field_flag_prefix(message: str) -> str:
    """A config's message ``"lr must be ..."`` as ``"--lr: lr must be ..."`` (the flag of
    the field it names first); other messages unchanged."""
    import re

    if message.startswith("--"):
        return message
    m = re.match(r"([a-z][a-z0-9_]*)(\[\d+\])?(:| must )", message)
    return f"--{m.group(1).replace('_', '-')}: {message}" if m else message


def _event_line(event: Any) -> str:
    """One line for a tyro parse-error event (tyro's hook API is internal: tyro is pinned to
    a minor series in pyproject.toml and tests/test_evaluation.py covers every case used)."""
    from tyro import _errors as E

    def flag(arg: Any) -> str:
        try:
            return "/".join(arg.lowered.name_or_flags)
        except AttributeError:
            return str(arg)

    if isinstance(event, E.InstantiationFailure):  # a config's ValueError names its field
        if event.argument is not None:
            return f"{flag(event.argument)}: {event.message}"
        return field_flag_prefix(str(event.message))
    if isinstance(event, E.BadValue):
        return f"{flag(event.argument)}: {event.reason}"
    if isinstance(event, E.InvalidChoice):
        return (
            f"{flag(event.argument)}: invalid choice {event.value!r} "
            f"(choose from {', '.join(map(str, event.choices))})"
        )
    if isinstance(event, E.UnrecognizedArgs):
        return f"unrecognized arguments: {' '.join(event.tokens)}"
    if isinstance(event, E.MissingArgs):
        names = []
        for a in event.missing_arguments:
            try:
                names.append(a.arg.display_name())
            except AttributeError:
                names.append(str(a))
        return f"the following arguments are required: {', '.join(names)}"
    return f"bad arguments ({type(event).__name__}); see --help"


def parse_typed(cls: type, argv: list[str], prog: str, default: Any = None) -> Any:
    """``cls`` from ``argv`` with tyro, flat flags (no ``--settings.`` prefixes); a bad value,
    unknown flag or a config's own ValueError raises :class:`CliError` (one line, status 2)."""
    import tyro
    from tyro import _errors

    def hook(event: Any) -> None:
        raise CliError(_event_line(event))

    check_empty_paths(cls, argv)
    with _errors.on_parse_error(hook):
        parsed = tyro.cli(
            cls, args=argv, prog=prog, default=default, config=(tyro.conf.OmitArgPrefixes,)
        )
    check_finite(parsed)
    return parsed


def _dataclasses_of(tp: Any, seen: set | None = None) -> list[type]:
    """The dataclasses reachable from the type ``tp`` (a dataclass, a union of them,
    ``Annotated`` ones, their nested fields)."""
    import dataclasses
    import typing

    seen = set() if seen is None else seen
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is not None:
        return [c for a in args for c in _dataclasses_of(a, seen)]
    if not (isinstance(tp, type) and dataclasses.is_dataclass(tp)) or tp in seen:
        return []
    seen.add(tp)
    out = [tp]
    try:
        hints = typing.get_type_hints(tp, include_extras=True)
    except Exception:  # a forward reference tyro resolves its own way
        return out
    for f in dataclasses.fields(tp):
        out += _dataclasses_of(hints.get(f.name), seen)
    return out


def _is_path_type(tp: Any) -> bool:
    import typing
    from pathlib import Path

    if tp is Path:
        return True
    return any(_is_path_type(a) for a in typing.get_args(tp))


def check_empty_paths(cls: Any, argv: list[str]) -> None:
    """A path flag given an empty value (``--out ''``, ``--out=``) is a one-line
    :class:`CliError` (an empty path would mean the working directory)."""
    import dataclasses
    import typing

    flags = set()
    for dc in _dataclasses_of(cls):
        try:
            hints = typing.get_type_hints(dc, include_extras=True)
        except Exception:
            continue
        for f in dataclasses.fields(dc):
            if _is_path_type(hints.get(f.name)):
                flags.add("--" + f.name.replace("_", "-"))
    for i, tok in enumerate(argv):
        name, eq, value = tok.partition("=")
        empty = (eq and not value.strip()) or (
            not eq and i + 1 < len(argv) and not argv[i + 1].strip()
        )
        if name in flags and empty:
            raise CliError(f"{name}: expected a path, got an empty string")


def check_finite(obj: Any, seen: int = 0) -> None:
    """No float option of a parsed config (nested ones included) is nan or infinite and no
    seed (``seed``, ``*_seed``) is negative: a one-line :class:`CliError` naming its flag."""
    import dataclasses
    import math

    if not dataclasses.is_dataclass(obj) or isinstance(obj, type) or seen > 8:
        return
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        seed = f.name == "seed" or f.name.endswith("_seed")
        if seed and isinstance(v, int) and not isinstance(v, bool) and not 0 <= v < 2**63:
            flag = "--" + f.name.replace("_", "-")
            raise CliError(f"{flag}: expected an integer in [0, 2**63), got {v}")
        vals = v if isinstance(v, tuple) else (v,)
        for x in vals:
            if isinstance(x, float) and not math.isfinite(x):
                flag = "--" + f.name.replace("_", "-")
                raise CliError(f"{flag}: expected a finite number, got {x}")
        check_finite(v, seen + 1)


# --- Output paths, checked before any work ---------------------------------------------------
# The fields of a command's config that name what it writes. A path whose name ends in one
# of FILE_SUFFIXES is a file, any other a directory (a store, a results directory).
OUTPUT_FIELDS = ("out", "png", "out_dir", "output")
FILE_SUFFIXES = (
    ".json",
    ".md",
    ".png",
    ".gif",
    ".pdf",
    ".svg",
    ".npz",
    ".npy",
    ".csv",
    ".txt",
    ".html",
    ".safetensors",
    ".pt",
    ".mp4",
)


def output_kind(path: Any) -> str:
    """ "file" or "dir": what an output path names (by its suffix, see FILE_SUFFIXES)."""
    from pathlib import Path

    return "file" if Path(path).suffix.lower() in FILE_SUFFIXES else "dir"


def check_output_path(path: Any, flag: str = "--out", kind: str | None = None) -> None:
    """Raise a one-line :class:`CliError` naming ``flag`` unless ``path`` can be written as
    a ``kind`` ("file" or "dir"; default :func:`output_kind`): not empty, not an existing
    entry of the other kind, and its nearest existing parent a directory this process may
    write in. Nothing is created."""
    import os
    from pathlib import Path

    if path is None:
        return
    if not str(path).strip():
        raise CliError(f"{flag}: expected a path, got an empty string")
    path = Path(path)
    kind = kind or output_kind(path)
    if path.exists() or path.is_symlink():
        if kind == "dir" and not path.is_dir():
            raise CliError(f"{flag}: {path} exists and is a file, not a directory")
        if kind == "file" and path.is_dir():
            raise CliError(f"{flag}: {path} is a directory, not a file")
        target = path if kind == "dir" else path.parent
    else:
        target = path.parent
    probe = Path(os.path.abspath(target))
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise CliError(f"{flag}: cannot write {path}: {probe} is a file, not a directory")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise CliError(f"{flag}: cannot write {path}: {probe} is not writable")
    if path.exists() and kind == "file" and not os.access(path, os.W_OK):
        raise CliError(f"{flag}: cannot write {path}: the file is not writable")


def check_outputs(config: Any) -> None:
    """:func:`check_output_path` for every output field (:data:`OUTPUT_FIELDS`) of a parsed
    command config, nested configs included; run before any work. A config class says what
    its outputs are with a class attribute ``OUTPUTS = {"out": "dir"}`` (field -> "file" or
    "dir"; other output fields are known by their suffix, :func:`output_kind`)."""
    import dataclasses
    from pathlib import PurePath

    if not dataclasses.is_dataclass(config) or isinstance(config, type):
        return
    kinds = getattr(type(config), "OUTPUTS", {})
    for f in dataclasses.fields(config):
        v = getattr(config, f.name)
        if (f.name in OUTPUT_FIELDS or f.name in kinds) and isinstance(v, PurePath | str):
            if isinstance(v, str) and (not v or v == "auto"):
                continue  # a str option's "" / "auto" (none, or next to another output)
            check_output_path(v, "--" + f.name.replace("_", "-"), kinds.get(f.name))
        elif dataclasses.is_dataclass(v):
            check_outputs(v)


def _type_name(tp: Any) -> str:
    import typing

    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is typing.Literal:
        return "one of " + ", ".join(map(repr, args))
    names = {int: "an integer", float: "a number", bool: "true or false", str: "a string"}
    return names.get(tp, getattr(tp, "__name__", str(tp)))


def _coerce(tp: Any, value: Any, where: str) -> Any:
    """``value`` (from a JSON config file) checked against the field type ``tp``: the same
    kinds of values the flag takes (an int field takes an integer, not ``true`` or
    ``"abc"``; a bool field ``true`` / ``false`` only; a Path a non-empty string), else a
    one-line :class:`CliError` naming the field and what it takes."""
    import dataclasses
    import math
    import types
    import typing
    from pathlib import Path

    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is typing.Annotated:
        return _coerce(args[0], value, where)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        arms = [a for a in args if a is not type(None)]
        errors = []
        for arm in arms:
            try:
                return _coerce(arm, value, where)
            except CliError as err:
                errors.append(err)
        if len(arms) == 1:
            raise errors[0]
        expected = " or ".join(_type_name(a) for a in arms)
        raise CliError(f"{where}: expected {expected}, got {value!r}")
    if value is None:
        raise CliError(f"{where}: expected {_type_name(tp)}, got null")
    if tp is Any:
        return value
    if origin is typing.Literal:
        if value not in args or isinstance(value, bool) != any(isinstance(a, bool) for a in args):
            raise CliError(
                f"{where}: invalid choice {value!r} (choose from {', '.join(map(str, args))})"
            )
        return value
    if tp is Path:
        if not isinstance(value, str):
            raise CliError(f"{where}: expected a path (a string), got {value!r}")
        if not value.strip():
            raise CliError(f"{where}: expected a path, got an empty string")
        return Path(value)
    if tp is bool:
        if not isinstance(value, bool):
            raise CliError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise CliError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise CliError(f"{where}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise CliError(f"{where}: expected a finite number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise CliError(f"{where}: expected a string, got {value!r}")
        return value
    if origin is tuple or tp is tuple:
        if not isinstance(value, list | tuple):
            raise CliError(f"{where}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if args and len(args) != len(value):
            raise CliError(f"{where}: expected a list of {len(args)}, got {value!r}")
        if not args:
            return tuple(value)
        pairs = enumerate(zip(args, value, strict=True))
        return tuple(_coerce(a, v, f"{where}[{i}]") for i, (a, v) in pairs)
    if origin is list:
        if not isinstance(value, list):
            raise CliError(f"{where}: expected a list, got {value!r}")
        if not args:
            return value
        return [_coerce(args[0], v, f"{where}[{i}]") for i, v in enumerate(value)]
    if origin is dict or tp is dict:
        if not isinstance(value, dict):
            raise CliError(f"{where}: expected a JSON object, got {value!r}")
        return value
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return value  # handled by from_dict
    return value


def from_dict(base: Any, data: dict, where: str = "--config") -> Any:
    """``base`` (a dataclass instance) with the fields in ``data`` replaced; nested
    dataclasses are merged field by field. Unknown keys, values of the wrong type and values
    the config's own validation rejects are one-line :class:`CliError` s naming the file,
    the field and its flag."""
    import dataclasses
    import typing

    if not isinstance(data, dict):
        raise CliError(f"{where}: expected a JSON object, got {data!r}")
    hints = typing.get_type_hints(type(base), include_extras=True)
    names = {f.name for f in dataclasses.fields(base)}
    changes = {}
    for key, value in data.items():
        if key not in names:
            raise CliError(f"{where}: unknown option {key!r} (one of {', '.join(sorted(names))})")
        current = getattr(base, key)
        if dataclasses.is_dataclass(current) and not isinstance(current, type):
            changes[key] = from_dict(current, value, f"{where}: {key}")
        else:
            flag = "--" + key.replace("_", "-")
            changes[key] = _coerce(hints[key], value, f"{where}: {key} ({flag})")
    try:
        return dataclasses.replace(base, **changes)
    except (ValueError, TypeError) as err:
        raise CliError(f"{where}: {field_flag_prefix(str(err))}") from None


def to_jsonable(obj: Any, skip: tuple[str, ...] = ()) -> Any:
    """A dataclass as the JSON that ``--config`` reads back (Paths as strings)."""
    import dataclasses
    from pathlib import PurePath

    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {
            f.name: to_jsonable(getattr(obj, f.name))
            for f in dataclasses.fields(obj)
            if f.name not in skip
        }
    if isinstance(obj, list | tuple):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, PurePath):
        return str(obj)
    return obj


def read_config_arg(argv: list[str]) -> tuple[dict, Any]:
    """The JSON object named by ``--config FILE`` in ``argv`` (``{}`` without one) and the
    path; a missing, non-JSON or non-object file is a one-line :class:`CliError`."""
    import argparse
    import json
    from pathlib import Path

    pre = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    pre.add_argument("--config", type=Path, default=None)
    known, _ = pre.parse_known_args(argv)
    if known.config is None:
        return {}, None
    try:
        data = json.loads(Path(known.config).read_text())
    except FileNotFoundError:
        raise CliError(f"--config: no such file {known.config}") from None
    except json.JSONDecodeError as err:
        raise CliError(f"--config {known.config}: not JSON ({err})") from None
    except RecursionError:
        raise CliError(f"--config {known.config}: JSON nested too deeply") from None
    except (OSError, UnicodeDecodeError) as err:
        raise CliError(f"--config {known.config}: cannot read it ({err})") from None
    if not isinstance(data, dict):
        raise CliError(f"--config {known.config}: expected a JSON object")
    return data, known.config


def parse_with_config(cls: type, argv: list[str], prog: str, base: Any = None) -> Any:
    """``cls`` from ``argv``: the defaults are ``base`` (``cls()`` when None) with the
    ``--config`` file's fields replaced; flags given override both. ``cls`` has a
    ``config: Path | None`` field so that tyro accepts the flag."""
    data, path = read_config_arg(argv)
    default = from_dict(cls() if base is None else base, data, f"--config {path}")
    return parse_typed(cls, argv, prog, default=default)


def legacy_argv(
    argv: list[str], aliases: dict[str, str] | None = None, comma_lists: tuple[str, ...] = ()
) -> list[str]:
    """``argv`` with the old spellings a generated command still accepts rewritten to its
    flags: ``aliases`` maps an old flag to the generated one (``--threads`` ->
    ``--num-threads``), and the value of a flag in ``comma_lists`` may be one comma-separated
    token (``--down-dims 32,64,128`` -> ``--down-dims 32 64 128``)."""
    aliases = aliases or {}
    out: list[str] = []
    split_next = False
    for tok in argv:
        if split_next and not tok.startswith("--"):
            out.extend(v for v in tok.split(",") if v)
            split_next = False
            continue
        split_next = False
        name, eq, value = tok.partition("=")
        name = aliases.get(name, name) if tok.startswith("--") else name
        if name in comma_lists:
            out.append(name)
            if eq:
                out.extend(v for v in value.split(",") if v)
            else:
                split_next = True
            continue
        out.append(name + eq + value)
    return out


def option_value(argv: list[str], flag: str) -> str | None:
    """The value given to ``flag`` in ``argv`` (the last one), or None: for the options
    whose value picks other options' defaults (``--protocol``) before the full parse."""
    import argparse

    pre = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    pre.add_argument(flag, default=None, nargs="?")
    known, _ = pre.parse_known_args(argv)
    return getattr(known, flag.lstrip("-").replace("-", "_"))


def command_main(
    argv: Sequence[str] | None,
    prog: str,
    parse: Callable[[list[str], str], Any],
    run: Callable[[Any], Any],
) -> int:
    """Every command's ``main(argv, prog)``: ``run(parse(argv, prog))`` (``sys.argv[1:]``
    when ``argv`` is None), user errors one line and status 2 (:func:`run_command`). The
    output paths are checked (:func:`check_outputs`) before ``run`` does any work;
    ``--debug`` (any command) also prints a user error's traceback."""
    args = sys.argv[1:] if argv is None else list(argv)
    debug = DEBUG_FLAG in args
    args = [a for a in args if a != DEBUG_FLAG]

    def work() -> Any:
        config = parse(args, prog)
        check_outputs(config)
        return run(config)

    return run_command(prog, work, debug=debug)
