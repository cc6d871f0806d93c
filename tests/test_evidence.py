"""A run's evidence chained (issue 23 item 6): the signed manifest and ``report --verify``."""

from __future__ import annotations

import json
import os
import shutil
import time

import pytest

from turbojet.cli import main as cli
from turbojet.evidence import MANIFEST, RECORD_KEY, sign_run, verify_run
from turbojet_shared.keys import write_key_file


def _run_folder(tmp_path):
    out = tmp_path / "run"
    (out / "figures").mkdir(parents=True)
    (out / "bus.log").write_text("(0.000000) vcan0 110##0ABCDEF\n" * 100)
    (out / "metrics.json").write_text(json.dumps({"false_alarms": 0}))
    (out / "figures" / "fig3.png").write_bytes(os.urandom(2000))
    write_key_file(out / "secoc.key")
    key = write_key_file(out / RECORD_KEY)
    sign_run(out, key)
    return out, key


def test_an_untouched_run_verifies_and_the_keys_are_not_signed(tmp_path, capsys):
    out, _ = _run_folder(tmp_path)
    manifest = json.loads((out / MANIFEST).read_text())
    assert sorted(manifest["files"]) == ["bus.log", "figures/fig3.png", "metrics.json"]
    v = verify_run(out)
    assert v.ok and v.covered == 3 and not v.not_covered
    assert cli(["report", "--verify", str(out)]) == 0
    assert "3 file(s) as the run signed them" in capsys.readouterr().out


@pytest.mark.parametrize("edit", ["bus.log line", "metrics value", "figure byte",
                                  "same size", "deleted", "manifest entry", "manifest hash"])
def test_every_edit_is_named(tmp_path, capsys, edit):
    out, _ = _run_folder(tmp_path)
    if edit == "bus.log line":
        text = (out / "bus.log").read_text().splitlines(keepends=True)
        (out / "bus.log").write_text("".join(text[:50] + text[51:]))  # one frame dropped
        want = "bus.log: changed since the run signed it"
    elif edit == "metrics value":
        (out / "metrics.json").write_text(json.dumps({"false_alarms": 1}))
        want = "metrics.json: changed"
    elif edit == "figure byte":
        data = bytearray((out / "figures" / "fig3.png").read_bytes())
        data[1000] ^= 1
        (out / "figures" / "fig3.png").write_bytes(bytes(data))
        want = "figures/fig3.png: changed"
    elif edit == "same size":
        (out / "metrics.json").write_text(json.dumps({"false_alarms": 7}))
        want = "metrics.json: changed"
    elif edit == "deleted":
        (out / "bus.log").unlink()
        want = "bus.log: missing"
    else:  # the manifest rewritten to match an edited file, without the key
        (out / "metrics.json").write_text(json.dumps({"false_alarms": 1}))
        m = json.loads((out / MANIFEST).read_text())
        import hashlib

        if edit == "manifest entry":
            del m["files"]["metrics.json"]
        else:
            m["files"]["metrics.json"] = {
                "sha256": hashlib.sha256((out / "metrics.json").read_bytes()).hexdigest(),
                "bytes": (out / "metrics.json").stat().st_size}
        (out / MANIFEST).write_text(json.dumps(m))
        want = "its signature does not hold"
    assert cli(["report", "--verify", str(out)]) == 1
    assert want in capsys.readouterr().out


def test_added_files_are_listed_not_failed_and_another_key_fails(tmp_path, capsys):
    out, _ = _run_folder(tmp_path)
    (out / "report").mkdir()
    (out / "report" / "metrics.json").write_text("{}")
    assert cli(["report", "--verify", str(out)]) == 0
    assert "report/metrics.json: not covered by the manifest" in capsys.readouterr().out
    other = tmp_path / "other.key"
    write_key_file(other)
    assert cli(["report", "--verify", str(out), "--record-key-file", str(other)]) == 1
    assert "signature does not hold" in capsys.readouterr().out


def test_a_folder_without_manifest_or_key_is_bad_input(tmp_path, capsys):
    out, _ = _run_folder(tmp_path)
    (out / RECORD_KEY).unlink()
    assert cli(["report", "--verify", str(out)]) == 2
    assert "record key file" in capsys.readouterr().err
    (out / MANIFEST).write_text("not json")
    assert cli(["report", "--verify", str(out)]) == 2
    assert "is not a manifest" in capsys.readouterr().err
    assert cli(["report", "--verify", str(tmp_path / "none")]) == 2
    assert cli(["report", "--verify", str(out), str(out / "bus.log")]) == 2


def test_only_what_the_run_wrote_is_signed(tmp_path, capsys):
    """A file an earlier run or report left in the folder untouched is not this run's
    evidence: named as there before, not signed -- known from a snapshot, not from clocks."""
    out = tmp_path / "run"
    out.mkdir()
    (out / "stale.csv").write_text("old")
    (out / "metrics.json").write_text("{}")
    os.utime(out / "stale.csv", (time.time() + 3600, time.time() + 3600))  # a skewed clock
    from turbojet.evidence import snapshot

    before = snapshot(out)
    (out / "bus.log").write_text("new")
    (out / "metrics.json").write_text('{"a": 1}')  # rewritten in place: the run's
    key = write_key_file(out / RECORD_KEY)
    sign_run(out, key, before)
    v = verify_run(out)
    assert v.ok and v.covered == 2 and v.preexisting == ["stale.csv"] and not v.not_covered
    assert cli(["report", "--verify", str(out)]) == 0
    assert "stale.csv: there before the run, not its output" in capsys.readouterr().out
    shutil.rmtree(out)


def test_a_key_put_in_the_folder_after_the_run_is_caught_by_the_printed_id(tmp_path, capsys):
    """A folder writer needs no key to re-sign when the key lives in the folder: replace it.
    The id the run printed (``--expect-key-id``) catches it; a key kept outside the folder is
    out of the writer's reach."""
    from turbojet.evidence import REQUIRED
    from turbojet_shared.keys import key_id

    out, key = _run_folder(tmp_path)
    printed = key_id(key)
    (out / "metrics.json").write_text(json.dumps({"false_alarms": 0, "forged": True}))
    (out / RECORD_KEY).unlink()
    sign_run(out, write_key_file(out / RECORD_KEY))  # the forger's
    assert cli(["report", "--verify", str(out)]) == 0  # without the id: cannot tell
    capsys.readouterr()
    assert cli(["report", "--verify", str(out), "--expect-key-id", printed]) == 1
    assert f"not the expected {printed}" in capsys.readouterr().out
    with pytest.raises(SystemExit) as bad:
        cli(["report", "--verify", str(out), "--expect-key-id", "xyz"])
    assert bad.value.code == 2
    # an external key: the folder holds none
    out2 = tmp_path / "run2"
    out2.mkdir()
    for name in REQUIRED:
        (out2 / name).write_text(name)
    outside = tmp_path / "keys" / "record.key"
    outside.parent.mkdir()
    ext = write_key_file(outside)
    sign_run(out2, ext)
    assert cli(["report", "--verify", str(out2)]) == 2  # no DIR/record.key
    assert cli(["report", "--verify", str(out2), "--record-key-file", str(outside)]) == 0
    capsys.readouterr()


def test_a_manifest_that_leaves_out_the_evidence_fails(tmp_path, capsys):
    from turbojet.evidence import snapshot

    out = tmp_path / "run"
    out.mkdir()
    (out / "bus.log").write_text("x")
    (out / "metrics.json").write_text("{}")
    key = write_key_file(out / RECORD_KEY)
    sign_run(out, key, snapshot(out))  # everything was there before: nothing signed
    assert cli(["report", "--verify", str(out)]) == 1
    text = capsys.readouterr().out
    assert "bus.log: not in the manifest, which must sign it" in text
    assert "metrics.json: not in the manifest" in text


def test_a_file_name_cannot_forge_a_verdict_line(tmp_path, capsys):
    out, _ = _run_folder(tmp_path)
    (out / "x\nall fine").write_text("")
    assert cli(["report", "--verify", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert not any(ln.startswith("all fine") for ln in lines)
    assert any("'" in ln and "not covered" in ln for ln in lines)
