"""What the checkpoints' checksums cost: the CRC-32 wrapped around a SAC checkpoint's parameter file
(Ant-v4 shapes) against the write of a full 1M-transition buffer file (whose arrays carry zip's own
CRC-32, computed by np.savez as before), and what the check adds to a resume (zipfile's testzip).

    python benchmarks/checksum_cost.py
"""
import os
import sys
import tempfile
import time
import zipfile
import zlib

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import plad_sac_jax as sac  # noqa: E402
from plad_utils.checkpoints import checkpoint_bytes  # noqa: E402
from plad_utils.safe_files import save_atomic  # noqa: E402
from flax import serialization  # noqa: E402
args = sac.resolve_args(sac.Args(env_id="Ant-v4"))
agent = sac.make_sac(args, 27, 8, np.ones(8), np.zeros(8))
payload = {"state": serialization.to_state_dict(agent.state._asdict()), "masks": serialization.to_state_dict(agent.masks._asdict())}
d = tempfile.mkdtemp(dir=os.path.dirname(os.path.abspath(__file__)))  # on the disk the runs use
def timed(f, n=3):
    ts = []
    for _ in range(n):
        t = time.perf_counter(); f(); ts.append(time.perf_counter() - t)
    return min(ts)
plain = timed(lambda: save_atomic(os.path.join(d, "p.msgpack"), serialization.msgpack_serialize(payload)))
crc = timed(lambda: save_atomic(os.path.join(d, "c.msgpack"), checkpoint_bytes(payload)))
rb = sac.ReplayBuffer(1_000_000, 27, 8, 0)
rb.written = rb.size = 1_000_000
for k in rb.FIELDS: getattr(rb, k)[:] = np.random.default_rng(0).standard_normal(getattr(rb, k).shape)
path = os.path.join(d, "rows.npz")
write = timed(lambda: save_atomic(path, lambda f: np.savez(f, **rb.rows(0, 1_000_000))), n=2)
size = os.path.getsize(path)
test = timed(lambda: zipfile.ZipFile(path).testzip(), n=2)
load = timed(lambda: dict(np.load(path)), n=2)
body = serialization.msgpack_serialize(payload)
crc_only = timed(lambda: zlib.crc32(body))
print(f"params msgpack {len(body)/1e6:.2f} MB: write {plain*1e3:.1f} ms plain, {crc*1e3:.1f} ms with CRC-32 (crc alone {crc_only*1e3:.2f} ms)")
print(f"full 1M Ant buffer {size/1e9:.2f} GB: write {write:.2f} s (zip CRC-32 included, as before); resume: testzip {test:.2f} s + load {load:.2f} s")
print(f"checksum cost at write: {(crc - plain + 0) / (write + plain) * 100:.2f}% of the checkpoint's write time (params CRC; the buffer's CRC is zip's own)")
__import__("shutil").rmtree(d)
