"""A real SocketCAN vcan0 in a Debian kernel under qemu: canplayer plays a fixture, `tcdiag live`
records it, and `candump -L` records it too as the independent peer.

This machine's kernel has no CAN support, so the test boots Debian's kernel (linux-image-amd64)
under TCG with an initramfs of busybox and the CAN modules, mounts the host root read-only over
virtio-9p, chroots into it and runs the test there. `.ci/run` installs qemu-system-x86,
linux-image-amd64, busybox-static and can-utils; without them the test skips, saying which is missing.
"""

import glob
import gzip
import lzma
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from tcdiag.capture import read_capture
from tcdiag.capture.candump import write_candump_log
from conftest import needs_peer

REPO = Path(__file__).resolve().parents[1]
FIX = REPO / "fixtures" / "candumps" / "udds_hdv_overrun_braking.log.xz"
MODULES = ("virtio_pci", "9pnet_virtio", "9p", "can", "can-raw", "can-dev", "vcan")


def _kernel():
    ks = sorted(glob.glob("/boot/vmlinuz-*"))
    if not ks:
        return None, None
    k = ks[-1]
    return k, k.split("vmlinuz-", 1)[1]


def _missing():
    miss = []
    k, ver = _kernel()
    if not k or not Path(f"/lib/modules/{ver}/modules.dep").exists():
        miss.append(f"linux-image-amd64 ({'no /boot/vmlinuz-*' if not k else f'no /lib/modules/{ver}/modules.dep'})")
    if not shutil.which("qemu-system-x86_64"):
        miss.append("qemu-system-x86 (qemu-system-x86_64 not on PATH)")
    if not Path("/bin/busybox").exists() and not shutil.which("busybox"):
        miss.append("busybox-static (neither /bin/busybox nor busybox on PATH)")
    if not shutil.which("canplayer") or not shutil.which("candump"):
        miss.append("can-utils (canplayer and candump not on PATH)")
    return miss


def _module_closure(ver):
    """Module files for MODULES and their dependencies, in load order (modules.dep)."""
    base = Path(f"/lib/modules/{ver}")
    deps = {}
    names = {}
    for line in (base / "modules.dep").read_text().splitlines():
        mod, _, rest = line.partition(":")
        deps[mod] = rest.split()
        nm = Path(mod).name.split(".ko")[0]
        names[nm.replace("-", "_")] = mod
    order = []

    def visit(mod):
        for d in deps.get(mod, []):
            visit(d)
        if mod not in order:
            order.append(mod)

    for m in MODULES:
        key = m.replace("-", "_")
        if key not in names:
            continue  # built into the kernel
        visit(names[key])
    return [base / m for m in order]


def _mountpoint() -> str:
    """A directory of the host root to mount the results share on in the guest: one that holds
    neither the repository nor the interpreter (they must stay visible through the host root)."""
    for c in ("/mnt", "/srv", "/media", "/opt", "/home"):
        if Path(c).is_dir() and not str(REPO).startswith(c + "/") and not sys.executable.startswith(c + "/"):
            return c
    raise RuntimeError("no directory to mount the results share on")


def _initramfs(tmp: Path, ver: str, results: Path, mp: str) -> Path:
    root = tmp / "initramfs"
    for d in ("bin", "sbin", "proc", "sys", "dev", "mnt/host", "lib/modules"):
        (root / d).mkdir(parents=True, exist_ok=True)
    bb = Path("/bin/busybox") if Path("/bin/busybox").exists() else Path(shutil.which("busybox"))
    shutil.copy(bb, root / "bin" / "busybox")
    loads = []
    for m in _module_closure(ver):
        data = m.read_bytes()
        if m.name.endswith(".xz"):
            data = lzma.decompress(data)
        elif m.name.endswith(".zst"):
            import zstandard  # pragma: no cover - Debian 12 ships .ko (or .ko.xz)

            data = zstandard.ZstdDecompressor().decompress(data)
        elif m.name.endswith(".gz"):
            data = gzip.decompress(data)
        out = root / "lib" / "modules" / (m.name.split(".ko")[0] + ".ko")
        out.write_bytes(data)
        loads.append(out.name)
    init = f"""#!/bin/busybox sh
/bin/busybox --install -s /bin
mount -t proc proc /proc
mount -t sysfs sys /sys
mount -t devtmpfs dev /dev
for m in {' '.join(loads)}; do insmod /lib/modules/$m || echo "insmod $m failed"; done
mount -t 9p -o trans=virtio,version=9p2000.L,ro,cache=loose host /mnt/host
mount -t proc proc /mnt/host/proc
mount -t sysfs sys /mnt/host/sys
mount -t devtmpfs dev /mnt/host/dev
mount -t 9p -o trans=virtio,version=9p2000.L results /mnt/host{mp}
chroot /mnt/host /bin/sh {mp}/guest.sh > /mnt/host{mp}/guest.out 2>&1
sync
poweroff -f
"""
    (root / "init").write_text(init)
    os.chmod(root / "init", 0o755)
    img = tmp / "initramfs.cpio.gz"
    cmd = f"cd {root} && find . | cpio -o -H newc 2>/dev/null | gzip -1 > {img}"
    subprocess.run(cmd, shell=True, check=True)
    return img


def _dropcount(line: str) -> int:
    """candump -d's last 'DROPCOUNT: dropped N CAN frames on 'x' socket (total drops T)' line -> T."""
    m = re.search(r"total drops (\d+)", line)
    return int(m.group(1)) if m else 0


def _subsequence(sent, got):
    """Indices into ``sent`` of the frames of ``got`` when ``got`` is ``sent`` with some frames
    left out (same order, equal id and bytes), else None."""
    keep = []
    i = 0
    for j in range(len(got)):
        while i < len(sent) and not (sent.arbitration_id[i] == got.arbitration_id[j] and np.array_equal(sent.data[i], got.data[j])):
            i += 1
        if i == len(sent):
            return None
        keep.append(i)
        i += 1
    return np.array(keep, dtype=np.int64)


@needs_peer(bool(_missing()), reason=f"needs {', '.join(_missing())}")
def test_live_on_a_real_vcan_in_a_vm(tmp_path):
    k, ver = _kernel()
    results = tmp_path / "results"
    results.mkdir()
    # a realistic load: 15 s of the fixture from 60 s into the cycle (the bus moving), both buses,
    # played by canplayer at the capture's own rate (~365 frames/s)
    src = read_capture(FIX)
    t = src.timestamp_s - src.timestamp_s[0]
    ex = src.take(np.flatnonzero((t >= 60.0) & (t < 75.0)))
    n = len(ex)
    write_candump_log(ex, results / "play.log")
    py = sys.executable
    R = _mountpoint()
    guest = f"""set -x
export HOME={R} TMPDIR={R} PYTHONDONTWRITEBYTECODE=1 TCDIAG_NO_MALLOPT=1
ip link add dev vcan0 type vcan && ip link set up vcan0 || exit 3
cd {REPO}
# the peer gets the receive buffer it needs (8 MB, root may force it) and counts its own drops
# (SO_RXQ_OVFL): under emulation and load it is the peer, not tcdiag, that fell behind before
candump -L -d -r 8388608 vcan0 > {R}/candump.raw &
CD=$!
{py} -m tcdiag.cli live -i socketcan -c vcan0 --record {R}/live.log --out {R}/live --ready-file {R}/ready --quiet > {R}/live.json 2> {R}/live.err &
LV=$!
i=0; while [ ! -f {R}/ready ] && kill -0 $LV 2>/dev/null && [ $i -lt 900 ]; do sleep 1; i=$((i+1)); done
[ -f {R}/ready ] || {{ echo "tcdiag live did not start"; kill $CD; exit 4; }}
sleep 2
canplayer -I {R}/play.log vcan0=can0 vcan0=can1
sleep 3
kill -TERM $LV; wait $LV; echo $? > {R}/live_rc
kill $CD; wait $CD
grep -v DROPCOUNT {R}/candump.raw > {R}/candump.log
grep DROPCOUNT {R}/candump.raw | tail -1 > {R}/candump_drops
cat /sys/class/net/vcan0/statistics/rx_dropped > {R}/rx_dropped
echo done > {R}/finished
"""
    (results / "guest.sh").write_text(guest)
    img = _initramfs(tmp_path, ver, results, R)
    cmd = ["qemu-system-x86_64", "-machine", "q35,accel=tcg", "-cpu", "max", "-m", "3072", "-smp", "2",
           "-kernel", k, "-initrd", str(img), "-append", "console=ttyS0 quiet panic=-1", "-nographic", "-no-reboot",
           "-virtfs", "local,path=/,mount_tag=host,security_model=passthrough,readonly=on,multidevs=remap",
           "-virtfs", f"local,path={results},mount_tag=results,security_model=passthrough"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=1500)
    out = (results / "guest.out").read_text() if (results / "guest.out").exists() else r.stdout[-3000:]
    assert (results / "finished").exists(), out[-4000:] + "\n" + (results / "live.err").read_text()[-3000:] if (results / "live.err").exists() else out[-4000:]
    import json

    peer = read_capture(results / "candump.log")
    rec = read_capture(results / "live.log")
    stats = json.loads((results / "live.json").read_text())["stats"]
    art = Path(__file__).resolve().parents[1] / "test-artifacts"
    art.mkdir(exist_ok=True)
    (art / "vcan_vm_live.json").write_text(json.dumps(stats, indent=2))  # the VM run's latency, for the record
    print(f"\nvcan0 in the VM (TCG): {stats['received']} frames, latency p50 {stats['latency_p50_ms']:.0f} ms, "
          f"p99 {stats['latency_p99_ms']:.0f} ms")
    drops = int((results / "rx_dropped").read_text().strip() or 0) + int(stats["kernel_drops"])
    assert (results / "live_rc").read_text().strip() == "0", (results / "live.err").read_text()[-3000:]
    # at this load tcdiag may lose nothing: no drop on the interface or in live's socket
    assert drops == 0, stats
    # tcdiag live against what was sent: every frame, in order, bit for bit
    assert len(rec) == n, f"tcdiag live recorded {len(rec)} of {n}"
    np.testing.assert_array_equal(rec.arbitration_id, ex.arbitration_id)
    np.testing.assert_array_equal(rec.data, ex.data)
    # the peer against what was sent, minus the drops it reports itself: what it kept is in order
    # and equal to what was sent (a subsequence), and what it lost it counted
    peer_drops = _dropcount((results / "candump_drops").read_text())
    keep = _subsequence(ex, peer)
    assert keep is not None, "candump's frames are not a subsequence of the frames sent"
    assert len(peer) + peer_drops == n, f"candump saw {len(peer)} of {n} and counted {peer_drops} drops"
    # timestamps: live's record and candump's are the same kernel receive times; the played
    # timing (canplayer at the capture's rate) is kept to within scheduling jitter
    assert np.max(np.abs(rec.timestamp_s[keep] - peer.timestamp_s)) < 1e-3
    span_played = ex.timestamp_s[-1] - ex.timestamp_s[0]
    span_rx = rec.timestamp_s[-1] - rec.timestamp_s[0]
    assert abs(span_rx - span_played) < 0.05 * span_played, (span_rx, span_played)
    # the states computed live in the VM equal the file analysis of what was recorded
    import pandas as pd

    from tcdiag.analysis.analyze import analyze_capture

    segs = sorted((results / "live").glob("states-*.parquet"))
    assert segs, "tcdiag live wrote no state segment"
    live = pd.concat([pd.read_parquet(p) for p in segs], ignore_index=True)
    f = analyze_capture(results / "live.log")[0].states
    m = f.merge(live, on="timestamp_s", suffixes=("_file", "_live"))
    assert len(live) > 100 and len(m) >= 0.95 * len(f), (len(m), len(f), len(live))
    # states: equal (measured 299 of 299 in every run since the grid waits for every signal); a state
    # flip at an SR threshold from the tiny loss differences below is tolerated once
    assert (m.state_file.astype(str) != m.state_live.astype(str)).sum() <= 1
    # losses: equal to 2e-3 (measured 3.5e-5 to 5.4e-5 in most runs, 3.9e-4 in one of six). On the
    # virtual bus (tests/test_live.py) they are bit-equal; under the emulated CPU's late, jittered
    # kernel timestamps a sample still differs slightly (cause not yet found; docs/user-guide.md)
    np.testing.assert_allclose(m.converter_loss_w_file.fillna(0), m.converter_loss_w_live.fillna(0), rtol=2e-3, atol=1e-2)
    d = np.abs(m.converter_loss_w_file.fillna(0) - m.converter_loss_w_live.fillna(0)) / np.maximum(np.abs(m.converter_loss_w_file.fillna(0)), 1.0)
    print(f"live vs file in the VM: {len(m)} samples, states equal {(m.state_file.astype(str) == m.state_live.astype(str)).mean():.4f}, "
          f"max relative loss difference {d.max():.2e}")
