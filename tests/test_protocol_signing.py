"""Key files (owner-only), tags, epochs (persisted, monotone) and the replay window."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from freesn_agent.errors import ConfigError
from protocol.errors import Replay, StaleEpoch
from protocol.signing import (
    TAG_LEN,
    EpochStore,
    ReplayWindow,
    SwarmKey,
    generate_key_file,
    load_key,
    main,
    wall_clock_epoch,
)


def test_generate_and_load_key(tmp_path: Path) -> None:
    p = tmp_path / "swarm.key"
    k = generate_key_file(p, key_id=7)
    assert stat.S_IMODE(p.stat().st_mode) == 0o600
    assert load_key(p) == k and k.key_id == 7 and len(k.secret) == 32
    assert "secret" not in repr(k) and k.secret.hex() not in repr(k)
    with pytest.raises(ConfigError, match="already exists"):
        generate_key_file(p)
    k2 = generate_key_file(p, overwrite=True)
    assert k2 != k


@pytest.mark.parametrize("mode", [0o640, 0o604, 0o644, 0o660, 0o601])
def test_group_or_world_accessible_key_refused(tmp_path: Path, mode: int) -> None:
    p = tmp_path / "k"
    generate_key_file(p)
    os.chmod(p, mode)
    with pytest.raises(ConfigError, match=rf"mode {mode:04o}.*owner only.*chmod 600"):
        load_key(p)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("zz\n", "not hexadecimal"),
        ("00" * 16 + "\n", "16 bytes"),
        ("00" * 32 + " 300\n", "key id"),
        ("", "expected"),
        ("00" * 32 + " 1 x\n", "expected"),
    ],
)
def test_bad_key_files(tmp_path: Path, text: str, match: str) -> None:
    p = tmp_path / "k"
    fd = os.open(p, os.O_WRONLY | os.O_CREAT, 0o600)
    os.write(fd, text.encode())
    os.close(fd)
    with pytest.raises(ConfigError, match=match):
        load_key(p)


def test_missing_key_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="does not exist"):
        load_key(tmp_path / "nope")


def test_cli_main(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main([str(tmp_path / "a.key"), "3"]) == 0
    assert "key id 3" in capsys.readouterr().out
    assert load_key(tmp_path / "a.key").key_id == 3
    assert main([]) == 2


def test_tag_is_truncated_hmac() -> None:
    import hashlib
    import hmac

    assert TAG_LEN == 16
    for n in (32, 47, 64):
        secret = bytes(range(100, 100 + n))
        k = SwarmKey(secret)
        for data in (b"", b"abc", bytes(1200), memoryview(b"xyz" * 50)):
            assert k.tag(data) == hmac.new(secret, data, hashlib.sha256).digest()[:16]
    k = SwarmKey(bytes(range(32)))
    assert k == SwarmKey(bytes(range(32))) and hash(k) == hash(SwarmKey(bytes(range(32))))
    with pytest.raises(ValueError):
        SwarmKey(b"short")


def test_epoch_store_monotone_across_restarts_and_clock_setbacks(tmp_path: Path) -> None:
    s = EpochStore(tmp_path / "epoch")
    assert s.previous() is None
    e1 = s.next_epoch(now_unix=1_765_000_000.7)
    assert e1 == 1_765_000_000
    e2 = s.next_epoch(now_unix=1_765_000_000.9)  # restarted within the same second
    assert e2 == e1 + 1
    e3 = s.next_epoch(now_unix=1_000.0)  # clock reset to 1970
    assert e3 == e2 + 1
    e4 = s.next_epoch(now_unix=1_765_100_000.0)  # clock fine again
    assert e4 == 1_765_100_000
    assert s.previous() == e4 and stat.S_IMODE((tmp_path / "epoch").stat().st_mode) == 0o600
    (tmp_path / "epoch").write_text("garbage")
    with pytest.raises(ConfigError, match="epoch file"):
        s.next_epoch()
    assert 1_700_000_000 < wall_clock_epoch() < 2**32


def test_replay_window_unit() -> None:
    w = ReplayWindow(epoch=5, size=8)
    for c in (0, 1, 2, 10):
        assert w.check(5, c) is False
        w.accept(5, c)
    with pytest.raises(Replay, match="already"):
        w.check(5, 10)
    with pytest.raises(Replay, match="behind"):
        w.check(5, 2)  # 8 behind top 10 with an 8-wide window
    assert w.check(5, 3) is False  # 7 behind: inside, not seen
    w.accept(5, 3)
    with pytest.raises(Replay):
        w.check(5, 3)
    with pytest.raises(StaleEpoch):
        w.check(4, 100)
    assert w.check(6, 0) is True  # restart
    w.accept(6, 0)
    assert w.epoch == 6 and w.top == 0
    with pytest.raises(StaleEpoch):
        w.check(5, 11)
    w.accept(6, 2**64 - 1)  # huge jump: no huge ints kept
    assert w.bits == 1 and w.top == 2**64 - 1
