# sweep on Kubernetes: one learner (a StatefulSet with a volume for its run
# directory), N actors (a Deployment), the run's configuration (a ConfigMap)
# and the shared token and TLS material (a Secret made from files that
# deploy/local/make-certs.sh writes into secrets/, which git ignores).
#
#   deploy/local/make-certs.sh deploy/k8s/secrets sweep-learner sweep-learner.sweep.svc
#   kubectl apply -k deploy/k8s
#   kubectl -n sweep scale deployment/sweep-actors --replicas=16
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: sweep
labels:
  - pairs:
      app.kubernetes.io/part-of: sweep
resources:
  - namespace.yaml
  - configmap.yaml
  - learner-service.yaml
  - learner-statefulset.yaml
  - actors-deployment.yaml
secretGenerator:
  - name: sweep-credentials
    files:
      - token=secrets/token
      - tls.crt=secrets/server.pem
      - tls.key=secrets/server.key
      - ca.crt=secrets/ca.pem
# The image the manifests run: point newName at your registry's copy
# (docker build -f deploy/docker/Dockerfile -t REGISTRY/sweep:TAG . && docker
# push …), with a new newTag for each push: the pods pull only an image their
# node does not have (imagePullPolicy: IfNotPresent, so that a locally built
# `sweep:latest` runs as it is).
images:
  - name: sweep
    newName: sweep
    newTag: latest
