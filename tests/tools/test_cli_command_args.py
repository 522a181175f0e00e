"""`tools.cli.command_args`: one command running another in-process with typed options."""
from __future__ import annotations

import pytest

from gains.config_validation import ConfigError
from tools.cli import _parser, command_args


@pytest.mark.parametrize("argv, options", [(["run", "--backend", "sim"], {"backend": "sim"}),
                                           (["fleet"], {}), (["demo"], {})])
def test_defaults_are_those_of_the_parser_and_options_override_them(argv, options):
    parsed = _parser().parse_args(argv)
    args = command_args(argv[0], **options)
    for k, v in vars(parsed).items():
        if not k.startswith("_"):
            assert getattr(args, k) == v, k


def test_options_override_the_defaults():
    args = command_args("run", backend="sim", h0=2.5, can_drop=0.05)
    assert (args.h0, args.can_drop, args.command) == (2.5, 0.05, "run")


def test_an_unknown_option_name_is_an_error():
    with pytest.raises(TypeError, match="h_0"):
        command_args("run", backend="sim", h_0=2.0)


def test_options_are_checked_as_on_the_command_line():
    with pytest.raises(ConfigError, match="--duration"):
        command_args("demo", duration=1e308)
