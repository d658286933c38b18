"""Runs a policy ONNX model on raw float32 inputs with Python's onnxruntime (CPU, one
thread), printing its outputs as JSON: the reference our policy-infer must equal.

Usage: run_policy.py MODEL INPUT.f32 BATCH
"""

import json
import sys

import numpy as np
import onnxruntime as ort


def main() -> None:
    model, raw, batch = sys.argv[1], sys.argv[2], int(sys.argv[3])
    x = np.fromfile(raw, dtype="<f4").reshape(batch, 3, 224, 224)
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    session = ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])
    names = [o.name for o in session.get_outputs()]
    values = session.run(names, {"image": x})
    print(json.dumps({name: value.astype(np.float64).tolist() for name, value in zip(names, values)}))


if __name__ == "__main__":
    main()
