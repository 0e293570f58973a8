"""The coordinator's TOML config (``freesn coordinator --config``): defaults, the fusion periods,
errors that name the file and the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from freesn_agent.errors import ConfigError
from freesn_coordinator import cli


def _write(tmp_path: Path, body: str) -> Path:
    p = tmp_path / "coordinator.toml"
    p.write_text('[coordinator]\nkey_file = "swarm.key"\n' + body, encoding="utf-8")
    return p


def test_defaults_fuse_at_2_hz_standing_and_20_hz_moving(tmp_path: Path) -> None:
    c = cli.load(str(_write(tmp_path, "")))
    assert c["fusion_interval_s"] == pytest.approx(0.5)
    assert c["moving_fusion_interval_s"] == pytest.approx(0.05)
    assert c["listen"] == ("127.0.0.1", 7600)


def test_moving_fusion_interval_is_read(tmp_path: Path) -> None:
    c = cli.load(str(_write(tmp_path, "fusion_interval_s = 1.0\nmoving_fusion_interval_s = 0.1\n")))
    assert (c["fusion_interval_s"], c["moving_fusion_interval_s"]) == (1.0, 0.1)


@pytest.mark.parametrize(
    ("body", "needle"),
    [
        ("moving_fusion_interval_s = 0.8\n", "moving_fusion_interval_s (0.8 s) is longer"),
        ("moving_fusion_interval_s = 0.0\n", "coordinator.moving_fusion_interval_s"),
        ("moving_fusion_interval_s = 'fast'\n", "coordinator.moving_fusion_interval_s"),
        ("fusion_rate = 2\n", "fusion_rate"),
    ],
)
def test_bad_fusion_settings_name_the_file_and_key(tmp_path: Path, body: str, needle: str) -> None:
    p = _write(tmp_path, body)
    with pytest.raises(ConfigError) as exc:
        cli.load(str(p))
    assert str(p) in str(exc.value)
    assert needle in str(exc.value)


def test_shipped_example_config_loads(tmp_path: Path) -> None:
    example = Path(__file__).resolve().parents[1] / "deploy" / "examples" / "coordinator.toml"
    c = cli.load(str(example))
    assert c["moving_fusion_interval_s"] == pytest.approx(0.05)
    assert c["moving_fusion_interval_s"] <= c["fusion_interval_s"]
