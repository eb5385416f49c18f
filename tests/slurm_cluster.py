"""A one-node SLURM cluster on this machine for the tests (Debian's slurm-wlm + munge).

:func:`start_cluster` writes a ``slurm.conf`` into a temporary folder and starts munged,
slurmctld and slurmd there on free ports (no system files touched); :meth:`Cluster.stop`
stops them by pid. :func:`missing` names what is not installed, for a skip reason.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

BINARIES = ("munged", "slurmctld", "slurmd", "sbatch", "squeue", "sinfo")
MUNGE_KEY = Path("/etc/munge/munge.key")

SLURM_CONF = """\
ClusterName=cpsbench
SlurmctldHost={host}(127.0.0.1)
SlurmUser={user}
SlurmdUser={user}
SlurmctldPort={ctld_port}
SlurmdPort={d_port}
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket={root}/munge.sock
StateSaveLocation={root}/state
SlurmdSpoolDir={root}/spool
SlurmctldPidFile={root}/slurmctld.pid
SlurmdPidFile={root}/slurmd.pid
SlurmctldLogFile={root}/log/slurmctld.log
SlurmdLogFile={root}/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
MpiDefault=none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
ReturnToService=2
SlurmdParameters=config_overrides
AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none
JobCompType=jobcomp/none
NodeName={host} NodeAddr=127.0.0.1 CPUs={cpus} RealMemory=8000 State=UNKNOWN
PartitionName=debug Nodes=ALL Default=YES MaxTime=INFINITE State=UP
"""


def missing() -> str | None:
    """Why no cluster can be started here (what is missing), or None."""
    absent = [
        b for b in BINARIES if shutil.which(b) is None and not Path(f"/usr/sbin/{b}").exists()
    ]
    if absent:
        return f"SLURM/munge not installed ({', '.join(absent)} missing): apt-get install slurm-wlm munge"
    if not os.access(MUNGE_KEY, os.R_OK):
        return f"{MUNGE_KEY} is not readable (run as root, or create the munge key)"
    return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _sbin(name: str) -> str:
    return shutil.which(name) or f"/usr/sbin/{name}"


@dataclass
class Cluster:
    root: Path
    conf: Path
    procs: list[subprocess.Popen] = field(default_factory=list)

    @property
    def env(self) -> dict[str, str]:
        return {"SLURM_CONF": str(self.conf)}

    def logs(self) -> str:
        return "\n".join(p.read_text()[-2000:] for p in sorted((self.root / "log").glob("*")))

    def stop(self) -> None:
        for proc in reversed(self.procs):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    proc.kill()
        subprocess.run([_sbin("munged"), "-s", f"--socket={self.root}/munge.sock"],
                       capture_output=True, timeout=20)  # fmt: skip


def start_cluster(root: Path, timeout_s: float = 60.0) -> Cluster:
    """munged + slurmctld + slurmd on this host, configured under ``root``; idle when returned."""
    for sub in ("state", "spool", "log"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    host = socket.gethostname().split(".")[0]
    import getpass

    conf = root / "slurm.conf"
    conf.write_text(SLURM_CONF.format(host=host, user=getpass.getuser(), root=root,
                                      ctld_port=_free_port(), d_port=_free_port(),
                                      cpus=os.cpu_count() or 1))  # fmt: skip
    cluster = Cluster(root, conf)
    subprocess.run(
        [_sbin("munged"), "-f", f"--socket={root}/munge.sock", f"--key-file={MUNGE_KEY}",
         f"--log-file={root}/log/munged.log", f"--pid-file={root}/munged.pid",
         f"--seed-file={root}/munged.seed"],
        check=True, capture_output=True, timeout=30,
    )  # fmt: skip
    env = {**os.environ, **cluster.env}
    for cmd in ([_sbin("slurmctld"), "-D", "-f", str(conf)],
                [_sbin("slurmd"), "-D", "-f", str(conf), "-N", host]):  # fmt: skip
        out = (root / "log" / f"{Path(cmd[0]).name}.out").open("w")
        cluster.procs.append(
            subprocess.Popen(
                cmd, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True
            )  # fmt: skip
        )
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        sinfo = subprocess.run(["sinfo", "-h", "-o", "%t"], env=env, capture_output=True,
                               text=True, timeout=20)  # fmt: skip
        if sinfo.stdout.strip() == "idle":
            return cluster
        time.sleep(1)
    cluster.stop()
    raise RuntimeError(f"the SLURM node did not become idle in {timeout_s} s:\n{cluster.logs()}")
