"""Launcher and CLI edge cases (issue 10, items 8 and 11): --duration 0, --no-record, a stop during the
sinks' start-up, router errors as one line, replay --through on a sink."""

import signal
import socket
import subprocess
import sys
import textwrap
import time

from tests.e2e import ROOT, Launch

PIPE = """
name: hard
cell: {cell}
nodes:
  source: {{type: "smoke:SOURCE", params: {{tick_hz: 20.0}}}}
  recorder: {{type: recorder}}
  rerun: {{type: rerun_mirror, params: {{mode: save}}, required: false}}
"""


def _pipe(tmp_path, cell, text=PIPE):
    p = tmp_path / f"{cell}.yaml"
    p.write_text(textwrap.dedent(text.format(cell=cell)))
    return p


def _cli(*args, cwd):
    return subprocess.run([sys.executable, "-m", "pbd.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}, timeout=120)


def test_duration_0_stops_at_once(tmp_path):
    p = _pipe(tmp_path, "hard_d0")
    with Launch(p, "--duration", "0", "--no-record", cwd=tmp_path) as la:
        assert la.wait(60) == 0
        assert any("duration 0 s elapsed" in x for x in la.lines), la.lines
    r = _cli("launch", p, "--duration", "-1", cwd=tmp_path)
    assert r.returncode == 2 and "--duration must be >= 0" in r.stderr


def test_no_record_writes_nothing(tmp_path):
    p = _pipe(tmp_path, "hard_nr")
    with Launch(p, "--duration", "1", "--no-record", cwd=tmp_path) as la:
        assert la.wait(60) == 0
    assert not (tmp_path / "recordings").exists()


def test_stop_during_sink_start_up_never_starts_producers(tmp_path):
    p = _pipe(tmp_path, "hard_sig")
    with Launch(p, "--record", tmp_path / "run", "--rerun", "none", cwd=tmp_path) as la:
        la.wait_for(r"\[pbd\] started recorder")
        la.signal(signal.SIGINT)
        assert la.wait(60) == 0
        text = "\n".join(la.lines)
    assert "started source" not in text and "not starting the other nodes" in text


def test_router_errors_are_one_line(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        p = _pipe(tmp_path, "hard_port", f'name: hp\nrouter: {{port: {port}}}\nnodes:\n  source: {{type: "smoke:SOURCE"}}\n'
                  .replace("{", "{{").replace("}", "}}"))
        r = _cli("launch", p, "--no-record", "--duration", "1", cwd=tmp_path)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "Address already in use" in r.stderr
    assert ".rs:" not in r.stderr and "Traceback" not in r.stderr
    p = _pipe(tmp_path, "hard_el", 'name: he\nrouter: {{extra_listen: ["garbage://x"]}}\nnodes:\n'
                                   '  source: {{type: "smoke:SOURCE"}}\n')
    r = _cli("check", p, cwd=tmp_path)
    assert r.returncode == 2 and "'garbage://x' is not a zenoh endpoint" in r.stderr


def test_replay_through_a_sink_is_refused_and_writes_nothing(tmp_path):
    r = _cli("replay", ROOT / "tests/fixtures/smoke.mcap", "--through", "recorder", cwd=tmp_path)
    assert r.returncode == 2 and "is a sink" in r.stderr
    assert not (tmp_path / "recordings").exists()


def test_ctrl_c_during_cli_start_up_is_one_line(capsys, monkeypatch):
    import argparse

    import pytest

    from pbd import cli

    def interrupted(args):
        raise KeyboardInterrupt  # Ctrl-C while a command imports its modules or starts up

    assert cli.run_command(argparse.Namespace(cmd="launch", fn=interrupted)) == 130
    assert capsys.readouterr().err == "pbd launch: interrupted\n"
    monkeypatch.setattr(cli, "_main", interrupted)
    with pytest.raises(SystemExit) as e:
        cli.main([])
    assert e.value.code == 130 and capsys.readouterr().err == "pbd: interrupted\n"


def test_an_unexpected_error_is_one_line_with_a_way_to_see_more(capsys):
    import argparse

    from pbd import cli

    def bug(args):
        raise KeyError("x")

    assert cli.run_command(argparse.Namespace(cmd="info", fn=bug)) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "internal error: KeyError" in err and "PBD_TRACEBACK=1" in err
