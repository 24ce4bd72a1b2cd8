# The model repository: one model directory per subdirectory (`xil export` output for the
# slim image, `xil train` output for the torch one). ReadOnlyMany: every replica mounts it.
# Fill it once, e.g. from a pod that mounts it read-write, with `kubectl cp`.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: xil-models
  labels:
    app.kubernetes.io/name: xil-policy
spec:
  accessModes: ["ReadOnlyMany"]
  resources:
    requests:
      storage: 1Gi
