"""Checks deploy/k8s without a cluster: every resource against the Kubernetes
schemas (kubernetes-validate, strict), the Secret the generator would make,
and the references between them (names, labels, ports, the learner's address).

    python deploy/k8s/validate.py [--kubernetes-version 1.33.0]

Exits 1 and names the file and the problem on the first failure.
"""

import argparse
import base64
import pathlib
import sys

import kubernetes_validate
import yaml

HERE = pathlib.Path(__file__).resolve().parent
# What deploy/local/make-certs.sh writes; the generator reads these files.
MADE_BY_MAKE_CERTS = {"token", "server.pem", "server.key", "ca.pem"}


def fail(where, why):
    print(f"deploy/k8s/{where}: {why}", file=sys.stderr)
    sys.exit(1)


def pod_specs(docs):
    for where, d in docs:
        if d["kind"] in ("Deployment", "StatefulSet"):
            yield where, d, d["spec"]["template"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--kubernetes-version", default="1.33.0")
    args = ap.parse_args()
    version = args.kubernetes_version

    kz = yaml.safe_load((HERE / "kustomization.yaml").read_text())
    docs = []
    for name in kz["resources"]:
        path = HERE / name
        if not path.exists():
            fail("kustomization.yaml", f"resource {name} does not exist")
        for d in yaml.safe_load_all(path.read_text()):
            try:
                kubernetes_validate.validate(d, version, strict=True)
            except kubernetes_validate.ValidationError as e:
                fail(name, f"{e.path}: {e.message}")
            except kubernetes_validate.utils.SchemaNotFoundError as e:
                fail(name, str(e))
            docs.append((name, d))

    # The Secret the generator makes, with placeholder contents.
    secrets = set()
    for g in kz.get("secretGenerator", []):
        data = {}
        for entry in g["files"]:
            key, _, source = entry.partition("=")
            file = pathlib.PurePosixPath(source).name
            if file not in MADE_BY_MAKE_CERTS:
                fail("kustomization.yaml", f"{source}: make-certs.sh writes no such file")
            data[key] = base64.b64encode(b"placeholder").decode()
        secret = {"apiVersion": "v1", "kind": "Secret", "metadata": {"name": g["name"]}, "data": data}
        try:
            kubernetes_validate.validate(secret, version, strict=True)
        except kubernetes_validate.ValidationError as e:
            fail("kustomization.yaml", f"secret {g['name']}: {e.message}")
        secrets.add((g["name"], frozenset(data)))

    configmaps = {d["metadata"]["name"]: d for _, d in docs if d["kind"] == "ConfigMap"}
    services = {d["metadata"]["name"]: d for _, d in docs if d["kind"] == "Service"}
    secret_names = {n for n, _ in secrets}
    secret_keys = {n: keys for n, keys in secrets}

    for where, owner, template in pod_specs(docs):
        labels = template["metadata"]["labels"]
        selector = owner["spec"]["selector"]["matchLabels"]
        if any(labels.get(k) != v for k, v in selector.items()):
            fail(where, f"selector {selector} does not match the pod labels {labels}")
        spec = template["spec"]
        volumes = {v["name"]: v for v in spec.get("volumes", [])}
        claims = {c["metadata"]["name"] for c in owner["spec"].get("volumeClaimTemplates", [])}
        for v in volumes.values():
            if "configMap" in v and v["configMap"]["name"] not in configmaps:
                fail(where, f"volume {v['name']}: no ConfigMap {v['configMap']['name']}")
            if "secret" in v and v["secret"]["secretName"] not in secret_names:
                fail(where, f"volume {v['name']}: no Secret {v['secret']['secretName']}")
        for c in spec["containers"]:
            ports = {p["name"] for p in c.get("ports", [])}
            for probe in ("readinessProbe", "livenessProbe"):
                p = c.get(probe, {}).get("tcpSocket", {}).get("port")
                if isinstance(p, str) and p not in ports:
                    fail(where, f"{c['name']}: {probe} names port {p!r}, not one of {sorted(ports)}")
            mounts = {m["mountPath"]: m["name"] for m in c.get("volumeMounts", [])}
            for m in mounts.values():
                if m not in volumes and m not in claims:
                    fail(where, f"{c['name']}: mounts {m!r}, which is no volume")
            # Every file a flag points at under a mounted Secret or ConfigMap exists there.
            for a in c.get("args", []):
                value = a.partition("=")[2] if a.startswith("--") else a
                for path, vol in mounts.items():
                    if value.startswith(path + "/"):
                        key = value[len(path) + 1:]
                        v = volumes.get(vol, {})
                        if "secret" in v and key not in secret_keys[v["secret"]["secretName"]]:
                            fail(where, f"{a}: the Secret has no key {key!r}")
                        if "configMap" in v and key not in configmaps[v["configMap"]["name"]]["data"]:
                            fail(where, f"{a}: the ConfigMap has no key {key!r}")
        if owner["kind"] == "StatefulSet":
            svc = services.get(owner["spec"]["serviceName"])
            if svc is None:
                fail(where, f"serviceName {owner['spec']['serviceName']}: no such Service")
            if any(labels.get(k) != v for k, v in svc["spec"]["selector"].items()):
                fail(where, f"Service {svc['metadata']['name']} does not select this pod")
            # The headless Service resolves to the one learner pod; its name
            # is what the certificate names (kustomization.yaml).
            learner_host = svc["metadata"]["name"]

    for where, owner, template in pod_specs(docs):
        for c in template["spec"]["containers"]:
            for a in c.get("args", []):
                if a.startswith("--learner="):
                    url = a.partition("=")[2]
                    if f"//{learner_host}:" not in url:
                        fail(where, f"{a}: the learner's Service is {learner_host}")

    text = (HERE / "kustomization.yaml").read_text()
    made = [l for l in text.splitlines() if "make-certs.sh" in l]
    if not any(f" {learner_host} " in l + " " for l in made):
        fail("kustomization.yaml", f"the make-certs.sh line must name {learner_host}, which actors dial")
    print(f"deploy/k8s: {len(docs)} resources and the Secret valid against Kubernetes {version}; references agree")


if __name__ == "__main__":
    main()
