# The server's config file (xil serve --config; every key: xil_server/serving/config.py,
# docs/operations.md). Mounted at /etc/xil by deployment.yaml.
apiVersion: v1
kind: ConfigMap
metadata:
  name: xil-server-config
  labels:
    app.kubernetes.io/name: xil-policy
data:
  server.json: |
    {
      "host": "0.0.0.0",
      "port": 50051,
      "models": "/models",
      "default_model": "lift-state-beso-onnx",
      "threads": 1,
      "batching": {"max_batch_size": 16, "max_wait_ms": 0, "mode": "step"},
      "sessions": {"max_sessions": 256, "idle_timeout_s": 300},
      "max_connection_age_s": 300,
      "drain_s": 10,
      "metrics_port": 9100,
      "metrics_host": "0.0.0.0"
    }
