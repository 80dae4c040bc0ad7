"""The command-line conventions every ``ldmg`` command follows.

A user error (a bad flag value, a missing or damaged file) is one line on stderr,
``ldmg CMD: error: ...``, and exit status 2; a config's own validation message (it names the
field and the allowed range) is that line. Programming errors keep their traceback.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from typing import Any

USER_ERRORS: tuple[type[BaseException], ...] = (ValueError, FileNotFoundError, KeyError)


class CliError(ValueError):
    """A user error raised by a command; printed as one line (exit status 2)."""


def error_line(prog: str, err: BaseException) -> str:
    """The one line printed for ``err``."""
    msg = str(err.args[0]) if isinstance(err, KeyError) and err.args else str(err)
    return f"{prog}: error: {msg.strip().splitlines()[0] if msg.strip() else type(err).__name__}"


def run_command(prog: str, main: Callable[..., Any], *args: Any) -> int:
    """Call ``main(*args)``; user errors become one line on stderr and status 2."""
    try:
        return int(main(*args) or 0)
    except USER_ERRORS as err:
        print(error_line(prog, err), file=sys.stderr)
        return 2


# --- Commands generated from typed configs (tyro) -------------------------------------------
# A command declares its options once, as a (frozen, validated) dataclass; its flags, help
# text (from the fields' comments and docstrings) and defaults come from that declaration.
# ``--config FILE.json`` supplies any of the fields (nested the way the dataclasses nest);
# flags given as well override the file. See docs/cli.md.


def field_flag_prefix(message: str) -> str:
    """A config's message ``"lr must be ..."`` as ``"--lr: lr must be ..."`` (the flag of
    the field it names first); other messages unchanged."""
    import re

    m = re.match(r"([a-z][a-z0-9_]*)(\[\d+\])? must ", message)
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

    with _errors.on_parse_error(hook):
        return tyro.cli(
            cls, args=argv, prog=prog, default=default, config=(tyro.conf.OmitArgPrefixes,)
        )


def _coerce(tp: Any, value: Any, where: str) -> Any:
    import dataclasses
    import typing
    from pathlib import Path

    if value is None:
        return None
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is typing.Annotated:
        return _coerce(args[0], value, where)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        arms = [a for a in args if a is not type(None)]
        return _coerce(arms[0], value, where) if len(arms) == 1 else value
    if tp is Path:
        return Path(value)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise CliError(f"{where}: expected a list, got {value!r}")
        return tuple(_coerce(args[0], v, where) for v in value)
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return value  # handled by from_dict
    return value


def from_dict(base: Any, data: dict, where: str = "--config") -> Any:
    """``base`` (a dataclass instance) with the fields in ``data`` replaced; nested
    dataclasses are merged field by field. Unknown keys are a one-line error."""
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
            changes[key] = _coerce(hints[key], value, f"{where}: {key}")
    return dataclasses.replace(base, **changes)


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
    when ``argv`` is None), user errors one line and status 2 (:func:`run_command`)."""
    args = sys.argv[1:] if argv is None else list(argv)
    return run_command(prog, lambda: run(parse(args, prog)))
