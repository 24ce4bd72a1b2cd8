# Headless: the name resolves to every ready pod's address, and clients balance over them
# themselves (PolicyClient("dns:///xil-policy:50051"): gRPC's round_robin). A ClusterIP
# Service would balance per TCP connection, and one long-lived HTTP/2 connection would put
# a client's every call on one pod (docs/scaling.md).
apiVersion: v1
kind: Service
metadata:
  name: xil-policy
  labels:
    app.kubernetes.io/name: xil-policy
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: xil-policy
  ports:
    - name: grpc
      port: 50051
      targetPort: 50051
      appProtocol: grpc
    - name: metrics
      port: 9100
      targetPort: 9100
