"""Every user error is one line on stderr ("helivs COMMAND: error: ...") and exit status 2, with
no traceback, on every command and transport: bad files and values, bad --connect URLs, busy
ports, every bad signing key, unusable --out folders, no C compiler. (In-process through
helivs.cli.main, which is what the `helivs` script runs; a few through a real process.)"""
from __future__ import annotations

import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from helivs.cli import main

REPO = Path(__file__).resolve().parents[2]
HEX = "00112233445566778899aabbccddeeff" * 2


def fails_cleanly(capfd, argv, says: str) -> str:
    rc = main(argv)
    err = capfd.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2, err
    assert "Traceback" not in err
    errors = [ln for ln in lines if ": error: " in ln]
    assert len(errors) == 1, err
    assert says in errors[0], err
    return errors[0]


# --- scenarios, on every command that takes one -----------------------------------------------

@pytest.fixture
def bad_scenarios(tmp_path):
    files = {}
    files["typo"] = tmp_path / "typo.toml"
    files["typo"].write_text('[targets]\nzbar = -60\n[plant]\nm = "4.5"\n')
    files["latin1"] = tmp_path / "latin1.toml"
    files["latin1"].write_bytes('name = "caf\xe9"\n'.encode("latin-1"))
    files["dir"] = tmp_path / "dir.toml"
    files["dir"].mkdir()
    files["variant"] = tmp_path / "variant.toml"
    files["variant"].write_text('[controller]\nvariant = "papr"\n[estimate]\nerror = "lowish"\n')
    return files


@pytest.mark.parametrize("command", [
    ["run", "--transport", "direct"], ["run", "--transport", "udp"], ["bridge"], ["controller"],
    ["stability"], ["hil"], ["sitl", "ardupilot"],
])
@pytest.mark.parametrize("which, says", [
    ("typo", "2 problems: plant.m: must be a finite number, got '4.5' (a string); targets.zbar: unknown key"),
    ("latin1", "not UTF-8 text"),
    ("dir", "is a directory"),
    ("variant", "controller.variant: must be one of"),
    ("missing", "no scenario file"),
])
def test_bad_scenarios_on_every_command(capfd, tmp_path, bad_scenarios, command, which, says):
    path = bad_scenarios.get(which, tmp_path / "missing.toml")
    fails_cleanly(capfd, [*command, str(path), *(["--out", str(tmp_path / "o")] if command[0] != "controller"
                                                 and command[0] != "stability" else [])], says)


def test_bad_values_on_the_command_line(capfd, tmp_path):
    out = str(tmp_path / "o")
    fails_cleanly(capfd, ["run", "--transport", "direct", "--duration", "1e9", "--out", out], "run.duration_s")
    fails_cleanly(capfd, ["run", "--duration", "0", "--out", out], "run.duration_s: must be a finite number > 0")
    fails_cleanly(capfd, ["hil", "hil", "--speed", "0", "--out", out], "--speed 0")
    fails_cleanly(capfd, ["hil", "hil", "--fault", "kill@99", "--out", out], "after the end of the run")
    fails_cleanly(capfd, ["run", "--transport", "direct", "--controller-mode", "rate", "--out", out],
                  "rate mode needs")


# --- --connect, ports ---------------------------------------------------------------------------

@pytest.mark.parametrize("url, says", [
    ("udpin:foo", "bad UDP URL"), ("udpout:127.0.0.1:0", "bad UDP URL"), ("tcpx:1.2.3.4:5", "unknown transport URL"), ("tcp:host", "bad TCP URL"),
    ("udpout:no-such-host.invalid:14560", "unknown host"), ("udpin:127.0.0.1:70000", "bad UDP URL"),
    ("serial:/dev/does-not-exist:57600", "cannot open the device"), ("serial:/dev/ttyS0:fast", "bad serial URL"),
])
@pytest.mark.parametrize("command", ["bridge", "controller"])
def test_bad_connect_urls(capfd, tmp_path, command, url, says):
    fails_cleanly(capfd, [command, "--connect", url, *(["--out", str(tmp_path / "o")] if command == "bridge" else [])],
                  says)


@pytest.mark.parametrize("command", ["bridge", "controller"])
def test_a_busy_port_is_one_line(capfd, tmp_path, command):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        fails_cleanly(capfd, [command, "--connect", f"udpin:127.0.0.1:{port}",
                              *(["--out", str(tmp_path / "o")] if command == "bridge" else [])],
                      f"UDP port 127.0.0.1:{port} for the MAVLink link is busy")


# --- signing keys ---------------------------------------------------------------------------------

@pytest.fixture
def keys(tmp_path):
    k = tmp_path / "keys"
    k.mkdir()
    (k / "empty").write_bytes(b"")
    (k / "raw16").write_bytes(bytes(range(16)))
    (k / "raw33").write_bytes(bytes(range(33)))
    (k / "hex63").write_text(HEX[:63] + "\n")
    (k / "nonhex").write_text("zz" * 32 + "\n")
    (k / "nonascii").write_bytes("é".encode() * 20)
    (k / "adir").mkdir()
    return k


@pytest.mark.parametrize("key, says", [
    ("empty", "empty"), ("raw16", "16 bytes"), ("raw33", "33 bytes"), ("hex63", "63 hex digits, want 64"),
    ("nonhex", "neither 32 raw bytes nor hex digits"), ("nonascii", "not ASCII"), ("adir", "is a directory"),
    ("missing", "no such file"),
])
@pytest.mark.parametrize("command", ["bridge", "controller", "hil"])
def test_every_bad_key_file(capfd, tmp_path, keys, command, key, says):
    extra = ["--out", str(tmp_path / "o")] if command != "controller" else []
    fails_cleanly(capfd, [command, "--signing-key-file", str(keys / key), *extra], "signing key file")
    fails_cleanly(capfd, [command, "--signing-key-file", str(keys / key), *extra], says)


@pytest.mark.parametrize("value, says", [
    (None, "is not set"), ("", "is empty"), ("xyz", "neither 32 raw bytes nor hex digits"),
    (HEX[:62], "62 hex digits, want 64"),
])
@pytest.mark.parametrize("command", ["bridge", "controller", "hil"])
def test_every_bad_key_env(capfd, monkeypatch, tmp_path, command, value, says):
    if value is None:
        monkeypatch.delenv("HELIVS_TEST_KEY", raising=False)
    else:
        monkeypatch.setenv("HELIVS_TEST_KEY", value)
    extra = ["--out", str(tmp_path / "o")] if command != "controller" else []
    fails_cleanly(capfd, [command, "--signing-key-env", "HELIVS_TEST_KEY", *extra], says)
    fails_cleanly(capfd, [command, "--signing-key-env", "NOT A NAME", *extra], "not an environment variable name")


# --- --out ----------------------------------------------------------------------------------------

@pytest.mark.parametrize("command", [["run", "--transport", "direct"], ["run"], ["bridge"], ["hil", "hil"]])
def test_unusable_out_folders(capfd, tmp_path, command):
    f = tmp_path / "a-file"
    f.write_text("x")
    fails_cleanly(capfd, [*command, "--out", str(f)], "exists and is not a directory")
    fails_cleanly(capfd, [*command, "--out", str(f / "under")], "is a file, not a directory")


def test_read_only_out_folders_as_an_ordinary_user():
    """Root writes anywhere, so the read-only cases run as user nobody (setpriv), when possible."""
    setpriv = shutil.which("setpriv")
    if os.geteuid() != 0 or setpriv is None:
        pytest.skip("needs root and setpriv to switch to an ordinary user")
    base = Path(tempfile.mkdtemp(prefix="helivs-ro-"))
    try:
        base.chmod(0o755)
        cache = base / "cache"
        cache.mkdir(mode=0o777)
        cache.chmod(0o777)
        ro = base / "ro"
        (ro / "existing").mkdir(parents=True)
        for d in (ro / "existing", ro):
            d.chmod(0o555)
        for out in (ro / "new", ro / "existing", ro / "new" / "deeper"):
            r = subprocess.run([setpriv, "--reuid=65534", "--regid=65534", "--clear-groups", sys.executable,
                                "-m", "helivs", "run", "--transport", "direct", "--out", str(out)],
                               capture_output=True, text=True, timeout=120, cwd="/",
                               env={**os.environ, "PYTHONPATH": str(REPO), "HELIVS_CACHE_DIR": str(cache)})
            if "helivs run:" not in r.stderr:
                pytest.skip(f"user nobody cannot run this checkout: {r.stderr[-300:]}")
            assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
            assert r.stderr.strip() == f"helivs run: error: --out {out}: not writable (permission denied)"
    finally:
        for d in (base / "ro" / "existing", base / "ro"):
            if d.exists():
                d.chmod(0o755)
        shutil.rmtree(base, ignore_errors=True)


# --- no C compiler, through the real entry point ----------------------------------------------

def test_no_c_compiler_is_one_line(tmp_path):
    env = {**os.environ, "PATH": str(Path(sys.executable).parent), "HELIVS_CACHE_DIR": str(tmp_path / "cache"),
           "PYTHONPATH": str(REPO)}
    env.pop("CC", None)
    r = subprocess.run([sys.executable, "-m", "helivs", "run", "--transport", "direct", "--duration", "0.1",
                        "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip() == "helivs run: error: no C compiler found (set CC, or install gcc)"


def test_help_lists_the_exit_codes_and_version():
    r = subprocess.run([sys.executable, "-m", "helivs", "--help"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "exit status (every command):" in r.stdout and "143" in r.stdout
    r = subprocess.run([sys.executable, "-m", "helivs", "--version"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.startswith("helivs ")


def test_the_exit_status_table_of_readme_and_help_agree():
    from helivs.commands.common import EXIT_CODES_TEXT
    readme = (REPO / "README.md").read_text().split("## Exit status")[1].split("\n## ")[0]
    in_readme = set()
    for cell in (row.split("|")[1] for row in readme.splitlines() if row.startswith("| ") and "status" not in row):
        in_readme |= set(re.findall(r"\d+", cell))
    in_help = set(re.findall(r"(?m)^ {2}(\d+)(?:, (\d+))?", EXIT_CODES_TEXT))
    in_help = {c for pair in in_help for c in pair if c} | set(re.findall(r"/ (\d+) terminated", EXIT_CODES_TEXT))
    assert in_readme == in_help == {"0", "1", "2", "3", "4", "70", "130", "141", "143"}


def test_campaign_without_dask_says_how_to_get_it(tmp_path):
    code = ("import sys; sys.modules['dask'] = sys.modules['distributed'] = None\n"
            "from helivs.cli import main\n"
            f"sys.exit(main(['campaign', 'smoke', '--workers', '1', '--out', {str(tmp_path / 'c')!r}, '-q']))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                       env={**os.environ, "PYTHONPATH": str(REPO)})
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "pip install 'helivs[campaign]'" in r.stderr and "--workers 0" in r.stderr
    assert not (tmp_path / "c" / "campaign.json").exists()           # refused before anything was written
