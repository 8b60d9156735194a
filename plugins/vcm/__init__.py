"""The demo classifier: a TimeSformer trained here (the paper's VCM, issue 4)."""
