apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: sweep-learner
spec:
  serviceName: sweep-learner
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: sweep-learner
  template:
    metadata:
      labels:
        app.kubernetes.io/name: sweep-learner
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      # Time to write the final checkpoint and resume state after SIGTERM.
      terminationGracePeriodSeconds: 60
      containers:
        - name: learner
          image: sweep
          # A locally built image (`docker build … -t sweep`) is used as it is;
          # on a cluster, push it and set `images` in kustomization.yaml.
          imagePullPolicy: IfNotPresent
          command: ["/usr/local/bin/sweep-learner-entrypoint"]
          args:
            - /data/run
            - /etc/sweep/run/train.toml
            - --listen=0.0.0.0:50051
            - --tls-cert=/etc/sweep/credentials/tls.crt
            - --tls-key=/etc/sweep/credentials/tls.key
            - --token-file=/etc/sweep/credentials/token
          env:
            - name: RUST_LOG
              value: info
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
          # TCP, not the gRPC probe: the kubelet's gRPC probe speaks no TLS.
          readinessProbe:
            tcpSocket:
              port: grpc
            periodSeconds: 5
          livenessProbe:
            tcpSocket:
              port: grpc
            initialDelaySeconds: 30
            periodSeconds: 20
          resources:
            # Memory is bounded by replay_capacity (500 k transitions: about
            # 100 MiB) plus the networks and the ingress queue.
            requests:
              cpu: "1"
              memory: 512Mi
            limits:
              cpu: "2"
              memory: 1Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: data
              mountPath: /data
            - name: run
              mountPath: /etc/sweep/run
              readOnly: true
            - name: credentials
              mountPath: /etc/sweep/credentials
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: run
          configMap:
            name: sweep-run
        - name: credentials
          secret:
            secretName: sweep-credentials
            defaultMode: 0440
        - name: tmp
          emptyDir: {}
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 2Gi
