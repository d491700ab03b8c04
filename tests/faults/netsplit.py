"""Two hosts on one machine: network namespaces on a veth pair, an impaired link, a cut.

Library (for tests/faults/test_fault_network.py):
    NetPair: namespaces "cell" (router, recorder, fake cell) and "ctl" (the runtime), joined by a
    veth pair with 192.0.2.1 (cell) and 192.0.2.2 (ctl) from TEST-NET-1, never routed anywhere
    else. Packet loss is a kernel nftables rule on the cell side's veth (both directions). Delay:
    this machine's kernel has no netem qdisc (CONFIG_NET_SCH_NETEM is off here and in CI), so when
    netem is missing the delay comes from `relay` below, a TCP relay in the ctl namespace that holds
    every chunk for the delay before passing it on (each direction). `cut()` sets the veth down.

Processes (`python tests/faults/netsplit.py ROLE ...`, run inside a namespace with `ip netns exec`):
    runtime PLAN --bus EP --result FILE   the runtime alone against a cell elsewhere (dry-run's
                                          runtime half); exit 0 done, 1 faulted, 2 bad input
    relay LISTEN_PORT TARGET_HOST TARGET_PORT DELAY_MS   the delaying TCP relay on 127.0.0.1
    watch EP STATE CYCLE                  prints 'entered' when the runtime enters STATE in CYCLE
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from dataclasses import dataclass

CELL_ADDR = "192.0.2.1"
CTL_ADDR = "192.0.2.2"


def need_root_and_tools() -> str:
    """'' when namespaces can be made here, else why not (the test fails with it: CI runs as root)."""
    if os.geteuid() != 0:
        return ("the network-split tests make network namespaces and need root (CI runs as root); "
                "run them as root, or deselect them with -k 'not network'")
    missing = [t for t in ("ip", "nft") if shutil.which(t) is None]
    if missing:
        return (f"the network-split tests need {' and '.join(missing)} (Debian iproute2, nftables): "
                "run scripts/setup-system.sh")
    return ""


def sh(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    r = subprocess.run(list(args), capture_output=True, text=True, timeout=30)
    if check and r.returncode != 0:
        raise RuntimeError(f"{' '.join(args)}: {r.stderr.strip() or r.stdout.strip()}")
    return r


@dataclass
class NetPair:
    tag: str  # unique per test, at most 10 characters: names of namespaces and links (<= 15 chars)

    def __post_init__(self) -> None:
        self.cell = f"crt{self.tag}c"
        self.ctl = f"crt{self.tag}r"
        self.veth_cell = f"crt{self.tag}vc"
        self.veth_ctl = f"crt{self.tag}vr"
        self.netem = False

    def up(self) -> NetPair:
        self.down()  # a namespace left by a killed run of a process with this pid (it is gone: pids are unique)
        try:
            sh("ip", "netns", "add", self.cell)
            sh("ip", "netns", "add", self.ctl)
            sh("ip", "link", "add", self.veth_cell, "type", "veth", "peer", "name", self.veth_ctl)
            sh("ip", "link", "set", self.veth_cell, "netns", self.cell)
            sh("ip", "link", "set", self.veth_ctl, "netns", self.ctl)
            for ns, dev, addr in ((self.cell, self.veth_cell, CELL_ADDR), (self.ctl, self.veth_ctl, CTL_ADDR)):
                sh("ip", "-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
                sh("ip", "-n", ns, "link", "set", dev, "up")
                sh("ip", "-n", ns, "link", "set", "lo", "up")
        except BaseException:
            self.down()
            raise
        return self

    def down(self) -> None:
        """Delete both namespaces (the veth pair goes with them); quiet if they are already gone."""
        for ns in (self.cell, self.ctl):
            sh("ip", "netns", "del", ns, check=False)
        sh("ip", "link", "del", self.veth_cell, check=False)

    def impair(self, loss_pct: float, delay_ms: float) -> bool:
        """Drop loss_pct % of packets each way on the link; delay with netem if the kernel has it.

        Returns True when netem does the delay (else run `relay` for it)."""
        if delay_ms > 0:
            added = []
            for ns, dev in ((self.cell, self.veth_cell), (self.ctl, self.veth_ctl)):
                r = sh("ip", "netns", "exec", ns, "tc", "qdisc", "add", "dev", dev, "root", "netem",
                       "delay", f"{delay_ms:g}ms", check=False)
                if r.returncode != 0:
                    for ns_, dev_ in added:  # all or nothing: else the relay would delay on top
                        sh("ip", "netns", "exec", ns_, "tc", "qdisc", "del", "dev", dev_, "root", check=False)
                    break
                added.append((ns, dev))
            else:
                self.netem = True
        if loss_pct > 0:
            per_mille = round(loss_pct * 10)
            rules = (
                "table inet cellrt_impair {\n"
                f"  chain egress {{ type filter hook output priority 0; policy accept;\n"
                f"    oifname \"{self.veth_cell}\" numgen random mod 1000 < {per_mille} counter drop\n  }}\n"
                f"  chain ingress {{ type filter hook input priority 0; policy accept;\n"
                f"    iifname \"{self.veth_cell}\" numgen random mod 1000 < {per_mille} counter drop\n  }}\n"
                "}\n"
            )
            r = subprocess.run(["ip", "netns", "exec", self.cell, "nft", "-f", "-"], input=rules, capture_output=True,
                               text=True, timeout=30)
            if r.returncode != 0:
                raise RuntimeError(f"nft: {r.stderr.strip()}")
        return self.netem

    def dropped(self) -> int:
        """Packets the loss rule has dropped so far (both directions)."""
        r = sh("ip", "netns", "exec", self.cell, "nft", "list", "table", "inet", "cellrt_impair", check=False)
        import re

        return sum(int(n) for n in re.findall(r"counter packets (\d+)", r.stdout))

    def cut(self) -> None:
        sh("ip", "-n", self.cell, "link", "set", self.veth_cell, "down")

    def exec_args(self, ns: str, *args: str) -> list[str]:
        return ["ip", "netns", "exec", ns, *args]

    def __enter__(self) -> NetPair:
        return self.up()

    def __exit__(self, *exc: object) -> None:
        self.down()


# --- the processes ------------------------------------------------------------------------------


def runtime_main(argv: list[str]) -> int:
    """The runtime half of a dry run, against a router elsewhere; the outcome as JSON in --result."""
    import argparse
    import dataclasses
    import json
    import time

    from cellrt.bus.session import Bus, BusConfig
    from cellrt.dryrun import DryRunOptions, prepare
    from cellrt.errors import CellrtError
    from cellrt.log import setup_logging
    from cellrt.runtime import Runtime

    p = argparse.ArgumentParser(prog="netsplit.py runtime")
    p.add_argument("plan")
    p.add_argument("--bus", required=True)
    p.add_argument("--bus-config", help="the runtime's credentials of the cell (its endpoint is replaced by --bus)")
    p.add_argument("--result", required=True)
    a = p.parse_args(argv)
    setup_logging()
    t0 = time.monotonic()

    def say(line: str) -> None:
        sys.stderr.write(f"[{time.monotonic() - t0:6.1f}s] {line}\n")
        sys.stderr.flush()

    out: dict = {"outcome": "", "fault": "", "lost": [], "cycles": []}
    try:
        prep = prepare(DryRunOptions(plan=a.plan))
        cfg = BusConfig.client(a.bus)
        if a.bus_config:
            cfg = dataclasses.replace(BusConfig.from_file(a.bus_config), connect=[a.bus])
        with Bus(cfg, prep.plan.job.cell_id, "runtime") as bus:
            rt = Runtime(prep.plan, prep.twin, bus, twin_hash=prep.twin_hash, progress=say)
            say(f"job {rt.job_id}: runtime on {a.bus}")
            result = rt.run()
            time.sleep(0.3)  # let the last records reach the recorder
            out.update(outcome=result.outcome, fault=result.fault, cycles=[c.index for c in result.cycles],
                       lost=list(rt._watch.lost) if rt._watch else [], end_ns=time.time_ns())
        say(f"job {rt.job_id}: {result.outcome}" + (f" ({result.fault})" if result.fault else ""))
        code = 0 if result.outcome == "done" else 1
    except CellrtError as e:
        say(f"error: {e}")
        out.update(outcome="error", fault=str(e))
        code = e.exit_code
    with open(a.result, "w") as f:
        json.dump(out, f)
    return code


def watch_main(argv: list[str]) -> int:
    """Print 'entered' (and exit) when the runtime enters STATE in CYCLE, as seen on the bus at EP."""
    import threading

    from cellrt import messages as m
    from cellrt import topics
    from cellrt.bus.session import Bus, BusConfig

    ep, state, cycle = argv[0], argv[1], int(argv[2])
    config = BusConfig.from_file(argv[3]) if len(argv) > 3 else BusConfig.client(ep)
    seen = threading.Event()

    def on_transition(msg: m.StateTransition, key: str) -> None:
        if msg.dest == state and msg.cycle == cycle:
            seen.set()

    with Bus(config, "cell1", "netwatch") as bus:
        bus.subscribe(topics.RUNTIME_TRANSITION, m.StateTransition, on_transition)
        print("watching", flush=True)
        ok = seen.wait(60.0)
    print("entered" if ok else "timeout", flush=True)
    return 0 if ok else 1


def relay_main(argv: list[str]) -> int:
    """Listen on 127.0.0.1:LISTEN_PORT, pass each connection to TARGET, each chunk DELAY_MS late."""
    import asyncio
    import signal

    listen_port, host, port, delay_ms = int(argv[0]), argv[1], int(argv[2]), float(argv[3])
    delay = delay_ms / 1e3

    async def pipe(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        loop = asyncio.get_running_loop()
        q: asyncio.Queue[tuple[float, bytes]] = asyncio.Queue()

        async def deliver() -> None:
            while True:
                due, data = await q.get()
                if not data:
                    break
                wait = due - loop.time()
                if wait > 0:
                    await asyncio.sleep(wait)
                writer.write(data)
                await writer.drain()

        task = asyncio.create_task(deliver())
        try:
            while True:
                data = await reader.read(65536)
                q.put_nowait((loop.time() + delay, data))
                if not data:
                    break
            await task
        except (ConnectionError, OSError):
            pass
        finally:
            task.cancel()
            writer.close()

    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            up_r, up_w = await asyncio.open_connection(host, port)
        except OSError:
            writer.close()
            return
        await asyncio.gather(pipe(reader, up_w), pipe(up_r, writer), return_exceptions=True)

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for s in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(s, stop.set)
        server = await asyncio.start_server(handle, "127.0.0.1", listen_port)
        print("ready", flush=True)
        async with server:
            await stop.wait()

    asyncio.run(main())
    return 0


if __name__ == "__main__":
    role, *rest = sys.argv[1:]
    sys.exit({"runtime": runtime_main, "relay": relay_main, "watch": watch_main}[role](rest))
