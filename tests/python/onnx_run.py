"""Run ONNX policies in onnxruntime: the second, independent consumer of crossroom's export.

Usage: onnx_run.py IN.safetensors OUT.safetensors MODEL.onnx [MODEL.onnx ...]

IN holds, per model index i, the inputs named "i/x" (and "i/h0", "i/c0" for the LSTM);
OUT receives "i/y" (and "i/hn", "i/cn").
"""
import sys

import numpy as np
import onnxruntime as ort
from safetensors.numpy import load_file, save_file


def main() -> None:
    inputs = load_file(sys.argv[1])
    out = {}
    for i, path in enumerate(sys.argv[3:]):
        sess = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
        feeds = {x.name: inputs[f"{i}/{x.name}"] for x in sess.get_inputs()}
        names = [o.name for o in sess.get_outputs()]
        for name, value in zip(names, sess.run(names, feeds)):
            out[f"{i}/{name}"] = np.ascontiguousarray(value, dtype=np.float32)
    save_file(out, sys.argv[2])


if __name__ == "__main__":
    main()
