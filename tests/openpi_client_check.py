"""Drives serve.py with the unmodified openpi-client from PyPI; run by tests/test_serve.py under
.venv-client's python (requirements-client.txt: openpi-client pins numpy < 2, the project does not).

Usage:
    .venv-client/bin/python tests/openpi_client_check.py PORT OBS.npz OUT.npz

OBS.npz holds head, wrist, head_past (the head view ModelConfig.history frames earlier), state and
prompt. OUT.npz gets: the metadata (as JSON), one WebsocketClientPolicy.infer reply, the H + 1 steps
of an ActionChunkBroker over a fresh connection (stacked), and the RuntimeError text the client
raises for an observation without images.
"""

import json
import sys

import numpy as np
from openpi_client.action_chunk_broker import ActionChunkBroker
from openpi_client.websocket_client_policy import WebsocketClientPolicy

port, obs_path, out_path = int(sys.argv[1]), sys.argv[2], sys.argv[3]
saved = np.load(obs_path)
obs = {
    "observation/head_image": saved["head"],
    "observation/wrist_image": saved["wrist"],
    "observation/head_image_past": saved["head_past"],
    "observation/state": saved["state"],
    "prompt": str(saved["prompt"]),
}
out = {}

policy = WebsocketClientPolicy(host="127.0.0.1", port=port)
meta = policy.get_server_metadata()
out["metadata"] = json.dumps(meta)
reply = policy.infer(obs)
assert isinstance(reply["server_timing"]["infer_ms"], float), reply["server_timing"]
for key in ("actions", "phase_plan", "phase_probs"):
    out[f"infer_{key}"] = reply[key]

broker = ActionChunkBroker(WebsocketClientPolicy(host="127.0.0.1", port=port), meta["action_horizon"])
steps = [broker.infer(obs) for _ in range(meta["action_horizon"] + 1)]  # the last one asks for a new chunk
for key in ("actions", "phase_plan", "phase_probs"):
    out[f"broker_{key}"] = np.stack([s[key] for s in steps])
assert all(isinstance(s["server_timing"]["infer_ms"], float) for s in steps)

try:
    policy.infer({"observation/state": obs["observation/state"], "prompt": obs["prompt"]})
    out["error"] = "no error raised"
except RuntimeError as err:
    out["error"] = str(err)

np.savez(out_path, **out)
print("ok")
