# N replicas of the slim server image (onnxruntime, no torch) serving the model repository
# on the xil-models volume with the config of configmap.yaml. For checkpoints served by
# torch, use the xil-server:torch image (Dockerfile, docs/containers.md). Readiness and
# liveness ask the standard gRPC health service: a replica reports SERVING once every model
# is loaded and warmed up, and NOT_SERVING while it drains after SIGTERM (drain_s, within
# terminationGracePeriodSeconds).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: xil-policy
  labels:
    app.kubernetes.io/name: xil-policy
spec:
  replicas: 3
  selector:
    matchLabels:
      app.kubernetes.io/name: xil-policy
  template:
    metadata:
      labels:
        app.kubernetes.io/name: xil-policy
    spec:
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
      containers:
        - name: server
          image: localhost/xil-server:slim
          imagePullPolicy: IfNotPresent
          command: ["xil", "serve", "--config", "/etc/xil/server.json"]
          env:
            # Reproducible MKL rounding across replicas (docs/scaling.md, failover).
            - name: MKL_CBWR
              value: COMPATIBLE
          # No `ports:` list: the headless Service targets the port by number, and podman
          # 4.3's `kube play` (the test here) would publish every listed port on the host.
          readinessProbe:
            grpc:
              port: 50051
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            grpc:
              port: 50051
            initialDelaySeconds: 30
            periodSeconds: 15
            failureThreshold: 3
          startupProbe:
            grpc:
              port: 50051
            periodSeconds: 2
            failureThreshold: 90
          resources:
            # One xil serve is about one busy core at saturation (results/benchmarks/fleet.json).
            requests:
              cpu: "1"
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 2Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: config
              mountPath: /etc/xil
              readOnly: true
            - name: models
              mountPath: /models
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: config
          configMap:
            name: xil-server-config
        - name: models
          persistentVolumeClaim:
            claimName: xil-models
            readOnly: true
        - name: tmp
          emptyDir: {}
