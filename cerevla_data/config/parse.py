"""Flags -> a command's config dataclass, with draccus (LeRobot's parser) doing the parsing.

Every command of the four tools is a `CommandConfig` dataclass. Flags are its fields, dotted for
sections (`--residual.type=frr --residual.path=DIR`, `--governor.tau_k=0.3`); `--flag value` and
`--flag=value` both work, a bare boolean (`--json`) means true, a list takes `[a,b]` or `a,b` or
the flag repeated, `--config_path=FILE` reads a YAML/JSON file of the same fields (flags win), and
`--SECTION.path` without `--SECTION.type` picks the one choice of that section that has a path.
A command names its positional arguments (`cerevla-data convert DIR`) in `POSITIONAL`; each is
also a flag (`--dataset=DIR`), and a list one takes every bare token after it (`merge A B`).
Old spellings (`--min-br`, `--residual frr:DIR`, ...) still parse for one release, each with a
deprecation line on stderr. Anything draccus refuses is one
`InputError` line.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import sys
import types
import typing
from dataclasses import dataclass
from typing import Callable, ClassVar

import draccus

from cerevla_data.errors import InputError

Legacy = Callable[[str], "list[str] | None"]  # an old flag's value -> today's flags (None: not an old spelling)


@dataclass(kw_only=True)
class CommandConfig:
    """Base of every command's config."""

    json: bool = False  # print a one-line JSON summary last

    POSITIONAL: ClassVar[tuple[str, ...]] = ()  # fields that may also be given without their flag, in order
    LEGACY: ClassVar[dict[str, Legacy]] = {}  # old flags of this command and what they mean today

    def validate(self) -> "CommandConfig":
        """Checks across fields; raises InputError (one line). Returns self."""
        return self


@dataclass(frozen=True)
class Flags:
    """What parsing needs to know about a config's flags."""

    names: frozenset[str]  # every flag path (`out`, `residual.type`, `residual.path`, ...)
    bools: frozenset[str]
    sequences: frozenset[str]
    path_choice: dict[str, str]  # section -> the choice that has a `path` field (where it is the only one)


def _unwrap(tp):
    """`X | None` -> X."""
    if isinstance(tp, types.UnionType) or typing.get_origin(tp) is typing.Union:
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return args[0] if len(args) == 1 else tp
    return tp


def flags_of(cls) -> Flags:
    names, bools, seqs, path_choice = set(), set(), set(), {}

    def walk(tp, prefix: str) -> None:
        hints = typing.get_type_hints(tp)
        for f in dataclasses.fields(tp):
            kind, name = _unwrap(hints[f.name]), prefix + f.name
            if isinstance(kind, type) and issubclass(kind, draccus.ChoiceRegistry):
                names.add(f"{name}.type")
                with_path = [c for c, sub in kind.get_known_choices().items()
                             if "path" in {g.name for g in dataclasses.fields(sub)}]
                if len(with_path) == 1:
                    path_choice[name] = with_path[0]
                for sub in kind.get_known_choices().values():
                    walk(sub, name + ".")
            elif dataclasses.is_dataclass(kind):
                walk(kind, name + ".")
            else:
                names.add(name)
                if kind is bool:
                    bools.add(name)
                elif typing.get_origin(kind) in (list, tuple):
                    seqs.add(name)

    walk(cls, "")
    return Flags(frozenset(names), frozenset(bools), frozenset(seqs), path_choice)


def _warn(prog: str, old: str, new: str) -> None:
    print(f"{prog}: {old} is deprecated and will be removed in the next release; use {new}", file=sys.stderr)


def normalize(cls, argv: list[str], prog: str) -> tuple[list[str], str | None]:
    """argv -> (`--name=value` tokens draccus reads, the --config_path file)."""
    flags = flags_of(cls)
    out: list[tuple[str, str]] = []
    config_path, positional, i = None, list(cls.POSITIONAL), 0
    while i < len(argv):
        token = argv[i]
        i += 1
        if token in ("-h", "--help"):
            out.append((token, ""))
            continue
        if not token.startswith("--"):
            if not positional:
                raise InputError(None, f"unexpected argument {token!r}")
            # A list field takes every bare token from here on (`merge A.parquet B.parquet`).
            out.append((positional[0] if positional[0] in flags.sequences else positional.pop(0), token))
            continue
        name, eq, value = token[2:].partition("=")
        if name not in flags.names and name not in cls.LEGACY and "-" in name:
            modern = name.replace("-", "_")
            if modern in flags.names or modern in cls.LEGACY:
                _warn(prog, f"--{name}", f"--{modern}")
                name = modern
        takes_value = name in cls.LEGACY or name == "config_path" or (
            name in flags.names and name not in flags.bools)
        if not eq:
            if name in flags.bools:
                if i < len(argv) and argv[i].lower() in ("true", "false"):
                    value, i = argv[i], i + 1
                else:
                    value = "true"
            elif takes_value and i < len(argv):
                value, i = argv[i], i + 1
        if name == "config_path":
            config_path = value
        elif name in cls.LEGACY and (new := cls.LEGACY[name](value)) is not None:
            _warn(prog, f"--{name} {value}", " ".join(new))
            out += [tuple(t[2:].split("=", 1)) for t in new]
        else:
            out.append((name, value))
        if name in positional:
            positional.remove(name)
    return _merge(out, flags), config_path


def _merge(pairs: list[tuple[str, str]], flags: Flags) -> list[str]:
    """Repeated or comma-separated values of a list flag become one `[a,b]`; a section's path
    without its type gets the type that has a path."""
    seqs: dict[str, list[str]] = {}
    tokens = []
    for name, value in pairs:
        if name in ("-h", "--help"):
            tokens.append(name)
        elif name in flags.sequences:
            items = value.strip("[]")
            seqs.setdefault(name, []).extend(v.strip() for v in items.split(",") if v.strip())
        else:
            tokens.append(f"--{name}={value}")
    tokens += [f"--{name}=[{','.join(items)}]" for name, items in seqs.items()]
    given = {t[2:].split("=", 1)[0] for t in tokens if t.startswith("--")}
    for section, choice in flags.path_choice.items():
        if f"{section}.path" in given and f"{section}.type" not in given:
            tokens.insert(0, f"--{section}.type={choice}")
    return tokens


def parse(cls, argv: list[str], prog: str, usage: str | None = None):
    """The validated config of `cls` from argv (InputError on bad flags; SystemExit(0) after --help).
    `prog` names the tool in deprecation lines, `usage` the command in --help."""
    tokens, config_path = normalize(cls, list(argv), prog)
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            cfg = draccus.parse(cls, config_path=config_path, args=tokens, prog=usage or prog, exit_on_error=False)
    except SystemExit as exc:
        if exc.code in (0, None):  # --help
            raise
        lines = [ln for ln in err.getvalue().strip().splitlines() if ln.strip()]
        raise InputError(None, (lines[-1] if lines else "invalid arguments").split("error: ", 1)[-1]) from None
    except FileNotFoundError:
        raise InputError(config_path, "no such config file") from None
    except Exception as exc:  # draccus' DecodingError / ParsingError, argparse's ArgumentError
        raise InputError(None, _message(exc)) from None
    return cfg.validate()


def _message(exc: Exception) -> str:
    text = " ".join(str(exc).split())
    if text.startswith("Missing required field(s)"):
        missing = text.split("`")[1::2]
        return "missing " + ", ".join(f"--{m}" for m in missing)
    return text
