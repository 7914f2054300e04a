# Headless: the StatefulSet's one pod, by name, for actors and policy clients.
apiVersion: v1
kind: Service
metadata:
  name: sweep-learner
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: sweep-learner
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
