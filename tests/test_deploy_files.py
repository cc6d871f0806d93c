"""The deployment files: systemd units, networkd files, docker-compose.yml, docker/Dockerfile.

- The two services go through `systemd-analyze verify`. It refuses an ExecStart=
  binary that does not exist, and /opt/turbojet/.venv/bin/python does not exist
  here, so the units are verified as copies with exactly that path replaced by
  this interpreter. verify only *warns* (exit 0) about unknown keys or bad
  values, so any line it prints about our units counts as a failure; broken
  copies check that this detection works.
- systemd-analyze knows nothing about .netdev/.network files; their keys are
  checked against the directive table compiled into systemd-networkd.
- docker-compose.yml is parsed with PyYAML (and, if docker compose / docker-compose
  is installed, validated by it); the Dockerfile's COPY set is checked to build
  the wheel.
"""

from __future__ import annotations

import itertools
import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SYSTEMD = REPO / "systemd"
SERVICES = ("turbojet-plant.service", "turbojet-ecu.service")
DEPLOY_PY = "/opt/turbojet/.venv/bin/python"
BUS_DEVICE = "sys-subsystem-net-devices-vcan0.device"

PLANT_ARGS = [
    "-m",
    "plant_sim",
    "--bus",
    "socketcan:vcan0",
    "--mode",
    "realtime",
    "--scenario",
    "nominal",
    "--drills",
    "--duration",
    "0",
]
ECU_ARGS = [
    "-m",
    "ecu",
    "--bus",
    "socketcan:vcan0",
    "--mode",
    "realtime",
    "--config",
    "/etc/turbojet/ecu.toml",
]


# --- unit-file parsing (systemd syntax: repeated keys allowed, '#'/';' comments) -------


def parse_unit(text: str) -> dict[str, dict[str, list[str]]]:
    sections: dict[str, dict[str, list[str]]] = {}
    current = None
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], {})
            continue
        assert current is not None, f"key outside a section: {raw!r}"
        key, sep, value = line.partition("=")
        assert sep, f"not KEY=VALUE: {raw!r}"
        current.setdefault(key.strip(), []).append(value.strip())
    return sections


def unit(name: str) -> dict[str, dict[str, list[str]]]:
    return parse_unit((SYSTEMD / name).read_text())


def one(sections, section: str, key: str) -> str:
    values = sections.get(section, {}).get(key)
    assert values, f"[{section}] {key}= missing"
    return values[-1]


def words(sections, section: str, key: str) -> list[str]:
    return " ".join(sections.get(section, {}).get(key, [])).split()


# --- systemd-analyze verify ------------------------------------------------------------


def systemd_analyze() -> str:
    exe = shutil.which("systemd-analyze")
    if exe is None:
        pytest.skip("systemd-analyze not installed (Debian package systemd)")
    return exe


def verify_problems(unit_files: list[Path]) -> list[str]:
    """What `systemd-analyze verify` says about these units ([] = clean)."""
    proc = subprocess.run(
        [
            systemd_analyze(),
            "verify",
            "--man=no",
            "--recursive-errors=one",
            *[str(p) for p in unit_files],
        ],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=unit_files[0].parent,
        check=False,
    )
    names = {p.name for p in unit_files} | {str(p.parent) for p in unit_files}
    problems = [
        ln for ln in (proc.stdout + proc.stderr).splitlines() if any(n in ln for n in names)
    ]
    if proc.returncode != 0:
        problems.append(f"exit {proc.returncode}: {proc.stderr.strip()[-500:]}")
    return problems


def deployable_copy(name: str, dest: Path, text: str | None = None) -> Path:
    """The unit with its /opt interpreter replaced by this one (which exists)."""
    text = (SYSTEMD / name).read_text() if text is None else text
    assert DEPLOY_PY in text, f"{name}: ExecStart no longer uses {DEPLOY_PY}"
    dest.mkdir(parents=True, exist_ok=True)
    out = dest / name
    out.write_text(text.replace(DEPLOY_PY, sys.executable))
    return out


def test_services_pass_systemd_analyze_verify(tmp_path):
    copies = [deployable_copy(n, tmp_path / "units") for n in SERVICES]
    assert verify_problems(copies) == []


BREAKAGES = {
    "unknown key": ("Restart=on-failure", "Restart=on-failure\nRestartt=always"),
    "bad value": ("CPUSchedulingPolicy=fifo", "CPUSchedulingPolicy=fifoo"),
    "bad section": ("[Service]", "[Servic]"),
    "bad header": ("[Service]", "[Service"),
    "bad restart": ("Restart=on-failure", "Restart=sometimes"),
}


@pytest.mark.parametrize("what", sorted(BREAKAGES))
def test_verify_catches_a_broken_unit(tmp_path, what):
    old, new = BREAKAGES[what]
    text = (SYSTEMD / "turbojet-ecu.service").read_text()
    assert old in text
    broken = deployable_copy("turbojet-ecu.service", tmp_path / "broken", text.replace(old, new, 1))
    assert verify_problems([broken]), f"systemd-analyze verify did not notice: {what}"


# --- what the services say --------------------------------------------------------------


@pytest.mark.parametrize(
    "name, args", [("turbojet-plant.service", PLANT_ARGS), ("turbojet-ecu.service", ECU_ARGS)]
)
def test_service_execstart_and_common_settings(name, args):
    u = unit(name)
    assert one(u, "Service", "ExecStart").split() == [DEPLOY_PY, *args]
    assert BUS_DEVICE in words(u, "Unit", "BindsTo") + words(u, "Unit", "Requires")
    assert BUS_DEVICE in words(u, "Unit", "After")
    assert one(u, "Service", "Restart") == "on-failure"
    assert one(u, "Service", "RestartSec")
    assert one(u, "Service", "DynamicUser") == "yes" or one(u, "Service", "User") != "root"
    families = words(u, "Service", "RestrictAddressFamilies")
    if families:  # a restriction must leave CAN sockets usable
        assert families[0] != "~" and {"AF_CAN", "AF_NETLINK", "AF_UNIX"} <= set(families)
    assert words(u, "Service", "PrivateNetwork") in ([], ["no"]), "vcan0 is in the host netns"
    assert one(u, "Install", "WantedBy") == "multi-user.target"


def test_ecu_is_realtime_and_independent_of_the_plant():
    u = unit("turbojet-ecu.service")
    assert one(u, "Service", "CPUSchedulingPolicy") == "fifo"
    prio = int(one(u, "Service", "CPUSchedulingPriority"))
    assert 1 <= prio <= 99
    assert one(u, "Service", "CPUAffinity") == "1"
    assert int(one(u, "Service", "LimitRTPRIO")) >= prio or "CAP_SYS_NICE" in words(
        u, "Service", "AmbientCapabilities"
    )
    assert one(u, "Service", "LimitMEMLOCK")
    assert words(u, "Service", "RestrictRealtime") in ([], ["no"])
    for key in ("Wants", "Requires", "Requisite", "BindsTo", "After", "PartOf"):
        assert not any("turbojet-plant" in w for w in words(u, "Unit", key)), key


# --- networkd files ----------------------------------------------------------------------


def networkd_directives() -> tuple[set[str], bytes]:
    for cand in ("/lib/systemd/systemd-networkd", "/usr/lib/systemd/systemd-networkd"):
        if Path(cand).exists():
            blob = Path(cand).read_bytes()
            table = {
                m.decode()
                for m in re.findall(
                    rb"(?<=\x00)([A-Z][A-Za-z0-9]*\.[A-Z][A-Za-z0-9]*)(?=\x00)", blob
                )
            }
            return table, blob
    pytest.skip("systemd-networkd not installed: cannot check .netdev/.network keys")


def networkd_problems(text: str) -> list[str]:
    table, _ = networkd_directives()
    problems = []
    for section, keys in parse_unit(text).items():
        for key in keys:
            if f"{section}.{key}" not in table:
                problems.append(f"unknown [{section}] {key}=")
    return problems


@pytest.mark.parametrize("name", ["vcan0.netdev", "vcan0.network"])
def test_networkd_files_use_known_directives(name):
    assert networkd_problems((SYSTEMD / name).read_text()) == []


def test_networkd_check_catches_unknown_keys():
    text = (SYSTEMD / "vcan0.netdev").read_text().replace("Kind=vcan", "Kind=vcan\nKnid=vcan")
    assert networkd_problems(text) == ["unknown [NetDev] Knid="]
    assert networkd_problems("[Netdev]\nName=vcan0\n")


def test_vcan0_netdev_and_network():
    _, blob = networkd_directives()
    nd = unit("vcan0.netdev")
    assert one(nd, "NetDev", "Name") == "vcan0"
    assert one(nd, "NetDev", "Kind") == "vcan"
    assert b"\x00vcan\x00" in blob, "this systemd-networkd has no vcan netdev kind"
    nw = unit("vcan0.network")
    assert one(nw, "Match", "Name") == "vcan0"
    assert one(nw, "Network", "LinkLocalAddressing") == "no"
    assert "Address" not in nw.get("Network", {}) and "DHCP" not in nw.get("Network", {})
    assert words(nw, "Link", "RequiredForOnline") == ["no"]


# --- docker-compose.yml --------------------------------------------------------------------


@pytest.fixture(scope="module")
def compose() -> dict:
    yaml = pytest.importorskip("yaml", reason="PyYAML missing: pip install '.[test]'")
    return yaml.safe_load((REPO / "docker-compose.yml").read_text())


def _cmd(service: dict) -> list[str]:
    cmd = service["command"]
    return cmd.split() if isinstance(cmd, str) else list(cmd)


def test_compose_services(compose):
    services = compose["services"]
    assert {"plant", "ecu"} <= set(services)
    for name, args in (("plant", PLANT_ARGS), ("ecu", ECU_ARGS)):
        svc = services[name]
        assert svc["network_mode"] == "host", name
        cmd = _cmd(svc)
        assert cmd[:3] == ["python", "-m", "plant_sim" if name == "plant" else "ecu"], cmd
        pairs = list(itertools.pairwise(cmd))
        assert ("--bus", "socketcan:vcan0") in pairs, cmd
        # the same process as the systemd unit runs
        assert cmd[1:] == args, cmd
        build = svc["build"]
        assert build["dockerfile"] == "docker/Dockerfile" and build.get("context", ".") == "."
    ecu = services["ecu"]
    assert ecu["cap_add"] == ["SYS_NICE"]
    assert ecu.get("cpuset") or ecu.get("ulimits", {}).get("rtprio")
    assert int(ecu["ulimits"]["rtprio"]) >= 1
    assert "depends_on" not in ecu, "the ECU must not depend on the plant"
    # SecOC keys as compose secrets, named by path; the ECU gets no drill key
    assert services["plant"]["secrets"] == ["turbojet-secoc.key", "turbojet-drill.key"]
    assert ecu["secrets"] == ["turbojet-secoc.key"]
    assert ecu["environment"]["TURBOJET_KEY_FILE"] == "/run/secrets/turbojet-secoc.key"
    assert "TURBOJET_DRILL_KEY_FILE" not in ecu["environment"]
    assert set(compose["secrets"]) == {"turbojet-secoc.key", "turbojet-drill.key"}


def test_compose_validates_with_docker_compose(tmp_path):
    if (
        shutil.which("docker")
        and subprocess.run(
            ["docker", "compose", "version"], capture_output=True, check=False
        ).returncode
        == 0
    ):
        cmd = ["docker", "compose"]
    elif shutil.which("docker-compose"):
        cmd = ["docker-compose"]
    else:
        pytest.skip("neither `docker compose` nor docker-compose installed")
    # The ECU's config bind source must exist for some versions; point it at a temp file.
    cfg = tmp_path / "ecu.toml"
    cfg.write_text("")
    proc = subprocess.run(
        [*cmd, "-f", str(REPO / "docker-compose.yml"), "config", "-q"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
        env={"PATH": "/usr/local/bin:/usr/bin:/bin", "TURBOJET_ECU_CONFIG": str(cfg),
             "TURBOJET_SECOC_KEY": str(cfg), "TURBOJET_DRILL_KEY": str(cfg)},
        check=False,
    )
    assert proc.returncode == 0, proc.stderr


# --- docker/Dockerfile ----------------------------------------------------------------------


def dockerfile_instructions() -> list[tuple[str, str]]:
    text = (REPO / "docker" / "Dockerfile").read_text().replace("\\\n", " ")
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            op, _, rest = line.partition(" ")
            out.append((op.upper(), rest.strip()))
    return out


def copy_sources() -> list[str]:
    srcs = []
    for op, rest in dockerfile_instructions():
        if op == "COPY":
            parts = [p for p in rest.split() if not p.startswith("--")]
            srcs += parts[:-1]
    return srcs


def test_dockerfile():
    ins = dockerfile_instructions()
    assert ins[0] == ("FROM", "python:3.11-slim")
    assert not any(op == "ENTRYPOINT" for op, _ in ins)
    runs = " && ".join(rest for op, rest in ins if op == "RUN")
    assert re.search(r"\bpip install \.(\s|$)", runs), runs
    srcs = copy_sources()
    assert srcs
    for src in srcs:
        assert (REPO / src).exists(), f"COPY {src}: not in the repo"
    assert ".venv" not in " ".join(srcs) and "." not in srcs


def test_dockerfile_copy_set_builds_the_wheel(tmp_path):
    """`pip install .` in the image sees only the COPYed files: they must suffice."""
    pytest.importorskip("hatchling", reason="hatchling not in this venv")
    ctx = tmp_path / "ctx"
    ctx.mkdir()
    for src in copy_sources():
        s = REPO / src
        if s.is_dir():
            shutil.copytree(s, ctx / src, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy2(s, ctx / src)
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "--no-index",
            "-q",
            "-w",
            str(tmp_path / "wheel"),
            str(ctx),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    wheels = list((tmp_path / "wheel").glob("*.whl"))
    assert len(wheels) == 1
    names = set(zipfile.ZipFile(wheels[0]).namelist())
    for needed in (
        "ecu/__init__.py",
        "plant_sim/__init__.py",
        "turbojet/__init__.py",
        "turbojet_shared/__init__.py",
        "turbojet_shared/data/engine.toml",
        "turbojet_shared/data/turbojet.dbc",
        "turbojet_shared/data/envelope-physical/design.toml",
        "turbojet_shared/data/envelope-physical/quasi_steady.toml",
        "turbojet_shared/data/campaigns/table1.toml",
    ):
        assert needed in names, needed
    # the wheel computes what this checkout computes: the same code version (a campaign
    # mixes no rows of other code, and a cluster's workers are checked by it)
    from turbojet.campaign.execute import code_version

    site = tmp_path / "site"
    zipfile.ZipFile(wheels[0]).extractall(site)
    proc = subprocess.run(
        [sys.executable, "-c", ("import turbojet, turbojet.campaign.execute as e; "
                                "print(turbojet.__file__); print(e.code_version())")],
        capture_output=True, text=True, timeout=120, check=False, cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(site)})
    assert proc.returncode == 0, proc.stderr[-2000:]
    where, version = proc.stdout.split()
    assert where.startswith(str(site))  # the wheel's copy was the one imported
    assert version == code_version()


def test_deployed_command_lines_parse_with_the_real_parsers():
    """The arguments the unit files and compose pass are accepted by the processes' CLIs."""
    import ecu.__main__ as ecu_main
    import plant_sim.__main__ as plant_main

    plant_ns = plant_main.build_parser().parse_args(PLANT_ARGS[2:])
    assert plant_ns.drills and plant_ns.duration == 0 and plant_ns.mode == "realtime"
    ecu_ns = ecu_main.build_parser().parse_args(ECU_ARGS[2:])
    assert ecu_ns.bus == "socketcan:vcan0" and str(ecu_ns.config) == "/etc/turbojet/ecu.toml"


def test_units_load_the_secoc_keys_as_credentials():
    """Issue 11: each service gets its SecOC keys through LoadCredential= (a private copy in
    $CREDENTIALS_DIRECTORY, where the processes look by name); the ECU never holds the drill
    key, so it cannot inject faults."""
    from turbojet_shared.keys import CREDENTIAL

    ecu = words(unit("turbojet-ecu.service"), "Service", "LoadCredential")
    plant = words(unit("turbojet-plant.service"), "Service", "LoadCredential")
    assert [w.split(":")[0] for w in ecu] == [CREDENTIAL["bus"]]
    assert sorted(w.split(":")[0] for w in plant) == sorted([CREDENTIAL["bus"],
                                                             CREDENTIAL["drill"]])
    for w in ecu + plant:
        assert w.split(":", 1)[1].startswith("/etc/turbojet/"), w
    for name in SERVICES:
        text = (SYSTEMD / name).read_text()
        assert "KEY_FILE=" not in text and "--key-file" not in text  # no key path games


def test_vcan0_carries_can_fd():
    text = (SYSTEMD / "vcan0.netdev").read_text()
    assert "MTUBytes=72" in text


# --- the production bench: the plant without its drill receiver (issue 23 item 5) -------

PRODUCTION_DROPIN = SYSTEMD / "production" / "turbojet-plant.service.d" / "no-drill-receiver.conf"


def _after_reset(values: list[str]) -> list[str]:
    """A list setting as systemd applies assignments in order: an empty one resets it."""
    out: list[str] = []
    for v in values:
        out = [] if v == "" else [*out, v]
    return out


def test_the_production_dropin_removes_the_drill_receiver_and_its_key(tmp_path):
    """The shipped plant unit with the production drop-in passes `systemd-analyze verify`
    (drop-ins found through SYSTEMD_UNIT_PATH), starts the plant with --no-drill-receiver and
    no --drills, and loads only the bus key: no drill key need exist on the host."""
    import plant_sim.__main__ as plant_main
    from turbojet_shared.keys import CREDENTIAL

    base = parse_unit((SYSTEMD / "turbojet-plant.service").read_text())
    drop = parse_unit(PRODUCTION_DROPIN.read_text())
    merged = {k: [*base["Service"].get(k, []), *drop["Service"].get(k, [])]
              for k in ("ExecStart", "LoadCredential")}
    exec_start = _after_reset(merged["ExecStart"])
    assert len(exec_start) == 1 and exec_start[0].split()[0] == DEPLOY_PY
    ns = plant_main.build_parser().parse_args(exec_start[0].split()[3:])
    assert ns.no_drill_receiver and not ns.drills and ns.drill_key_file is None
    creds = _after_reset(merged["LoadCredential"])
    assert [c.split(":")[0] for c in creds] == [CREDENTIAL["bus"]]
    # what systemd itself says of the pair
    units = tmp_path / "units"
    copy = deployable_copy("turbojet-plant.service", units)
    (units / "turbojet-plant.service.d").mkdir()
    (units / "turbojet-plant.service.d" / PRODUCTION_DROPIN.name).write_text(
        PRODUCTION_DROPIN.read_text().replace(DEPLOY_PY, sys.executable))
    env = {**os.environ, "SYSTEMD_UNIT_PATH": f"{units}:"}
    proc = subprocess.run([systemd_analyze(), "verify", "--man=no", str(copy)],
                          capture_output=True, text=True, timeout=60, env=env, check=False)
    assert proc.returncode == 0 and "no-drill-receiver.conf" not in proc.stdout + proc.stderr, (
        proc.stdout + proc.stderr)
    # and it would notice a broken drop-in
    (units / "turbojet-plant.service.d" / PRODUCTION_DROPIN.name).write_text(
        PRODUCTION_DROPIN.read_text().replace(DEPLOY_PY, sys.executable) + "Restartt=always\n")
    proc = subprocess.run([systemd_analyze(), "verify", "--man=no", str(copy)],
                          capture_output=True, text=True, timeout=60, env=env, check=False)
    assert "no-drill-receiver.conf" in proc.stdout + proc.stderr
