"""Command-line flags from the hyperparameter dataclasses: one field, one flag."""

import argparse
import dataclasses
import importlib
import types
import typing


class Failed(RuntimeError):
    """A command that cannot finish, for a reason its message states (a stage that failed, a
    training run that diverged, an export that torch and onnxruntime disagree on):
    `__main__.run` prints it without a traceback, as it prints a refusal of the input."""


class Missing(Failed, ImportError):
    """An optional part a command needs is not installed; the message says how to install it."""


def require(module: str, install: str):
    """`import module`, or Missing naming how to install it."""
    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise Missing(f"{module} is not installed: {install}") from e


def arg(default=dataclasses.MISSING, help: str = "", positional: bool = False, choices=None, minimum=None):
    """A dataclass field that carries its own --help text, and for a number the least value its
    flag takes (seeds take none below 0 without saying: numpy and torch refuse them)."""
    meta = {"help": help, "positional": positional, "choices": choices, "minimum": minimum}
    return dataclasses.field(default=default, metadata=meta)


def _at_least(kind, minimum):
    """argparse's `type` for a `kind` of at least `minimum`: a flag below it is refused as the
    command line is read, naming the flag, as a value that does not parse is."""
    def parse(text):
        value = kind(text)
        if value < minimum:
            raise argparse.ArgumentTypeError(f"{value} is below {minimum}")
        return value
    parse.__name__ = kind.__name__
    return parse


def add_dataclass_arguments(parser: argparse.ArgumentParser, cls) -> None:
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        kind = hints[f.name]
        if typing.get_origin(kind) in (typing.Union, types.UnionType):  # `str | None`
            kind = next(t for t in typing.get_args(kind) if t is not type(None))
        kw = {"help": f.metadata.get("help", "")}
        required = f.default is dataclasses.MISSING
        if not required:
            kw["default"] = f.default
            kw["help"] += f" (default: {f.default})"
        if kind is bool:
            kw["action"] = argparse.BooleanOptionalAction
        elif typing.get_origin(kind) is tuple:  # tuple[float, float] or tuple[int, ...]
            inner = typing.get_args(kind)
            kw.update(nargs="+" if inner[-1] is Ellipsis else len(inner), type=inner[0],
                      choices=f.metadata.get("choices"))
        else:
            minimum = f.metadata.get("minimum")
            if minimum is None and kind is int and (f.name == "seed" or f.name.endswith("_seed")):
                minimum = 0
            kw.update(type=kind if minimum is None else _at_least(kind, minimum), choices=f.metadata.get("choices"))
        if f.metadata.get("positional"):
            parser.add_argument(f.name, **kw)
        else:
            parser.add_argument("--" + f.name.replace("_", "-"), dest=f.name, required=required, **kw)


def parse_into(cls, namespace: argparse.Namespace):
    values = {f.name: getattr(namespace, f.name) for f in dataclasses.fields(cls)}
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})
