"""Magnetic localizer: features, ONNX inference, post-processing, tracker (Sec. III-B)."""
