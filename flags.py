"""Command-line flags from documented config dataclasses: the one flag system of every script.

A script's config is a dataclass whose fields are declared with `opt(default, help, choices)`;
`parse_config` gives each field a flag (`batch_size` -> `--batch-size`, a bool -> `--x/--no-x`)
whose help is the field's documentation, after applying the `--preset` the config names, if it
has a `preset` field. Imports nothing of the project, so every file may use it.

Usage:
    @dataclass
    class MyConfig:
        preset: str = opt("default", "which preset", ("default", "tiny"))
        steps: int = opt(100, "optimizer steps")

    cfg = parse_config(MyConfig, {"default": {}, "tiny": {"steps": 5}}, argv, "what the script does")
"""

from __future__ import annotations

import argparse
from dataclasses import field, fields


class FlagError(ValueError):
    """A flag's value cannot work; the message names the flag."""


def opt(default, help, choices=None, type=None):
    """A documented config field: its help text and choices also make its command-line flag; `type`
    parses the flag's text where the default cannot tell it (a default of None)."""
    return field(default=default, metadata={"help": help, "choices": choices, "type": type})


def make_config(cls, presets, preset="default", **overrides):
    """A config from a named preset with fields overridden."""
    return cls(preset=preset, **{**presets[preset], **overrides})


def parse_config(cls, presets, argv, description):
    """--preset picks the preset (when the config has one); every other field has a flag."""
    if presets is None:
        base = cls()
    else:
        first = argparse.ArgumentParser(add_help=False)
        first.add_argument("--preset", default="default", choices=tuple(presets))
        base = make_config(cls, presets, first.parse_known_args(argv)[0].preset)
    p = argparse.ArgumentParser(description=description)
    for f in fields(cls):
        default, flag = getattr(base, f.name), "--" + f.name.replace("_", "-")
        kw = dict(default=default, help=f"{f.metadata['help']} (default: {default})")
        if isinstance(default, bool):
            p.add_argument(flag, action=argparse.BooleanOptionalAction, **kw)
        else:
            parse = f.metadata["type"] or type(default)
            p.add_argument(flag, type=parse, choices=f.metadata["choices"], **kw)
    return cls(**vars(p.parse_args(argv)))


def check(cfg, rules):
    """Refuse the first field of `cfg` that breaks its rule in `rules` {field: (test, what it must be)},
    naming the flag; fields the config does not have are skipped."""
    for name, (ok, rule) in rules.items():
        if hasattr(cfg, name) and not ok(getattr(cfg, name)):
            raise FlagError(f"--{name.replace('_', '-')} must be {rule}, got {getattr(cfg, name)}")
