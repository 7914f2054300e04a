# Scale to as many actors as the cluster has cores for:
#   kubectl -n sweep scale deployment/sweep-actors --replicas=16
apiVersion: apps/v1
kind: Deployment
metadata:
  name: sweep-actors
spec:
  replicas: 4
  selector:
    matchLabels:
      app.kubernetes.io/name: sweep-actor
  template:
    metadata:
      labels:
        app.kubernetes.io/name: sweep-actor
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: actor
          image: sweep
          # A locally built image (`docker build … -t sweep`) is used as it is;
          # on a cluster, push it and set `images` in kustomization.yaml.
          imagePullPolicy: IfNotPresent
          args:
            - actor
            - --learner=https://sweep-learner:50051
            - --transport=grpc
            - --tls-ca=/etc/sweep/credentials/ca.crt
            - --token-file=/etc/sweep/credentials/token
            # The learner may be (re)starting: keep trying, backing off.
            - --retry-for=86400
          env:
            - name: RUST_LOG
              value: warn
          resources:
            requests:
              cpu: "1"
              memory: 128Mi
            limits:
              cpu: "1"
              memory: 256Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: credentials
              mountPath: /etc/sweep/credentials
              readOnly: true
      volumes:
        - name: credentials
          secret:
            secretName: sweep-credentials
            defaultMode: 0440
