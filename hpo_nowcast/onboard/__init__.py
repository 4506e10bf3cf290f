"""On board: the model-level export, the runtime, the streaming Nowcaster with its health
checks and on-line map, replay, latency.

What a ship's computer runs. An ``.onnx`` model loads with numpy and ONNX Runtime alone:
``runtime``, ``formats`` and ``nowcaster`` import torch only for the formats that need it.
Imports the stages below it (data, models, evaluation), never the study.
"""
