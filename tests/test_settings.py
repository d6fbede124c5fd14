"""Settings written once: the command line built from configuration dataclasses (device.settings)."""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import pytest

from device.errors import ConfigError
from device.settings import Settings, setting
from teleop.cli.options import add_settings, settings_from_args
from teleop.control.modes import SlaveConfig
from teleop.nodes.master import MasterConfig
from teleop.nodes.operator import OperatorConfig
from teleop.nodes.process import LoopOptions


@dataclass(frozen=True)
class Demo(Settings):
    timeout: float = setting(0.014, "silence before safe-hold", unit="ms", scale=1e-3, bounds=(1e-3, 0.016),
                             cli="--timeout-ms")
    limit: float = setting(1.5, "force limit", unit="N", bounds=(0.0, 3.3), open_low=True)
    offset: tuple[float, float, float] = setting((0.0, 0.0, 0.0), "offset", unit="m", metavar=("X", "Y", "Z"))
    model: str = setting("rigid", "model", choices=("rigid", "paper"))
    labels: tuple[str, ...] | None = setting(None, "labels")
    fast: bool = setting(True, "go fast")
    hidden: int = setting(7, "not on the command line", cli_hidden=True)


def parse(cls, argv):
    p = argparse.ArgumentParser()
    add_settings(p, cls)
    return settings_from_args(cls, p.parse_args(argv))


@pytest.mark.parametrize("cls", [Demo, MasterConfig, LoopOptions, OperatorConfig, SlaveConfig])
def test_no_options_give_the_dataclass_defaults(cls):
    assert parse(cls, []) == cls()


def test_units_are_converted_to_si_and_shown_in_the_command_line_unit():
    c = parse(Demo, ["--timeout-ms", "12", "--offset", "0.01", "0", "-0.02", "--labels", "A", "B", "--no-fast"])
    assert c.timeout == pytest.approx(0.012, abs=1e-15)
    assert c.offset == (0.01, 0.0, -0.02) and c.labels == ("A", "B") and c.fast is False and c.hidden == 7
    p = argparse.ArgumentParser()
    add_settings(p, Demo)
    text = p.format_help()
    assert "--timeout-ms MS" in text and "default 14 ms; [1, 16] ms" in text
    assert "--hidden" not in text


@pytest.mark.parametrize("argv, message", [
    (["--timeout-ms", "30"], "timeout (--timeout-ms) = 30 ms is outside [1, 16] ms"),
    (["--limit", "0"], "limit (--limit) = 0 N is outside (0, 3.3] N"),
    (["--limit", "nan"], "limit (--limit) = nan N is outside (0, 3.3] N"),
])
def test_out_of_range_values_are_refused_naming_the_option(argv, message):
    with pytest.raises(ConfigError) as err:
        parse(Demo, argv)
    assert message in str(err.value)


def test_a_dataclass_built_in_code_is_checked_too():
    with pytest.raises(ConfigError, match="model .--model. = 'urdf' is not one of: rigid, paper"):
        Demo(model="urdf")
    with pytest.raises(ConfigError, match="fade must start before it ends"):
        MasterConfig(fade=(0.010, 0.005))
    assert LoopOptions(rate=500.0).dt == pytest.approx(2e-3)
