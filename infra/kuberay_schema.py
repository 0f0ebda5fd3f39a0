"""Offline validation of KubeRay manifests (ray.io/v1 RayJob and RayService).

CI has no cluster and no network, so this is a JSON-schema subset of KubeRay's CRDs (written
from its API reference: RayJobSpec, RayServiceSpec, RayClusterSpec, HeadGroupSpec,
WorkerGroupSpec, AutoscalerOptions; the core/v1 pod fields these manifests use), validated
with `jsonschema`, plus the checks the API server or the operator would make at apply time and
a schema cannot express (replica ranges, requests <= limits, GPU requests equal to limits,
fixed image tags, a Serve config Ray Serve accepts).

    errors = validate_manifest(yaml.safe_load(open("infra/kuberay/rayjob-build-map.yaml")))
    fuseloc infra check infra/kuberay/
"""
from __future__ import annotations

import re
import warnings
from pathlib import Path

from ..core.errors import FormatError

DNS1123 = r"^[a-z0-9]([-a-z0-9]*[a-z0-9])?$"
QUANTITY = {"anyOf": [{"type": "integer", "minimum": 0},
                      {"type": "string", "pattern": r"^[0-9]+(\.[0-9]+)?(m|k|M|G|T|P|Ki|Mi|Gi|Ti|Pi)?$"}]}
STRING_MAP = {"type": "object", "additionalProperties": {"type": "string"}}
RESOURCES = {"type": "object", "additionalProperties": False,
             "properties": {"requests": {"type": "object", "additionalProperties": QUANTITY},
                            "limits": {"type": "object", "additionalProperties": QUANTITY}}}
ENV_VAR = {
    "type": "object", "required": ["name"], "additionalProperties": False,
    "properties": {
        "name": {"type": "string", "pattern": r"^[-._a-zA-Z][-._a-zA-Z0-9]*$"},
        "value": {"type": "string"},
        "valueFrom": {"type": "object", "additionalProperties": False, "minProperties": 1, "maxProperties": 1,
                      "properties": {
                          "secretKeyRef": {"type": "object", "required": ["key", "name"], "additionalProperties": False,
                                           "properties": {"name": {"type": "string"}, "key": {"type": "string"},
                                                          "optional": {"type": "boolean"}}},
                          "configMapKeyRef": {"type": "object", "required": ["key", "name"],
                                              "properties": {"name": {"type": "string"}, "key": {"type": "string"},
                                                             "optional": {"type": "boolean"}}},
                          "fieldRef": {"type": "object", "required": ["fieldPath"]}}},
    },
    "not": {"required": ["value", "valueFrom"]},
}
CONTAINER = {
    "type": "object", "required": ["name", "image"], "additionalProperties": False,
    "properties": {
        "name": {"type": "string", "pattern": DNS1123},
        "image": {"type": "string", "minLength": 1},
        "imagePullPolicy": {"enum": ["Always", "IfNotPresent", "Never"]},
        "command": {"type": "array", "items": {"type": "string"}},
        "args": {"type": "array", "items": {"type": "string"}},
        "env": {"type": "array", "items": ENV_VAR},
        "envFrom": {"type": "array", "items": {"type": "object"}},
        "resources": RESOURCES,
        "ports": {"type": "array", "items": {
            "type": "object", "required": ["containerPort"], "additionalProperties": False,
            "properties": {"name": {"type": "string", "maxLength": 15}, "protocol": {"enum": ["TCP", "UDP", "SCTP"]},
                           "containerPort": {"type": "integer", "minimum": 1, "maximum": 65535}}}},
        "volumeMounts": {"type": "array", "items": {
            "type": "object", "required": ["name", "mountPath"],
            "properties": {"name": {"type": "string"}, "mountPath": {"type": "string", "pattern": "^/"},
                           "readOnly": {"type": "boolean"}, "subPath": {"type": "string"}}}},
        "lifecycle": {"type": "object", "additionalProperties": False,
                      "properties": {"preStop": {"type": "object"}, "postStart": {"type": "object"}}},
        "securityContext": {"type": "object"},
        "livenessProbe": {"type": "object"}, "readinessProbe": {"type": "object"},
        "workingDir": {"type": "string"},
    },
}
POD_TEMPLATE = {
    "type": "object", "required": ["spec"], "additionalProperties": False,
    "properties": {
        "metadata": {"type": "object", "properties": {"labels": STRING_MAP, "annotations": STRING_MAP}},
        "spec": {"type": "object", "required": ["containers"], "properties": {
            "containers": {"type": "array", "minItems": 1, "items": CONTAINER},
            "initContainers": {"type": "array", "items": CONTAINER},
            "volumes": {"type": "array", "items": {"type": "object", "required": ["name"],
                                                   "properties": {"name": {"type": "string", "pattern": DNS1123}}}},
            "tolerations": {"type": "array", "items": {
                "type": "object", "properties": {"operator": {"enum": ["Exists", "Equal"]},
                                                 "effect": {"enum": ["NoSchedule", "PreferNoSchedule", "NoExecute"]}}}},
            "nodeSelector": STRING_MAP,
            "serviceAccountName": {"type": "string"},
            "affinity": {"type": "object"},
            "securityContext": {"type": "object"},
            "imagePullSecrets": {"type": "array"},
        }, "additionalProperties": False},
    },
}
REPLICAS = {"type": "integer", "minimum": 0, "maximum": 2147483647}
HEAD_GROUP = {
    "type": "object", "required": ["template"], "additionalProperties": False,
    "properties": {"template": POD_TEMPLATE, "rayStartParams": STRING_MAP, "serviceType": {"type": "string"},
                   "headService": {"type": "object"}, "enableIngress": {"type": "boolean"}},
}
WORKER_GROUP = {
    "type": "object", "required": ["groupName", "template", "minReplicas", "maxReplicas"], "additionalProperties": False,
    "properties": {"groupName": {"type": "string", "pattern": DNS1123}, "replicas": REPLICAS,
                   "minReplicas": REPLICAS, "maxReplicas": REPLICAS, "idleTimeoutSeconds": {"type": "integer"},
                   "rayStartParams": STRING_MAP, "template": POD_TEMPLATE, "numOfHosts": {"type": "integer", "minimum": 1},
                   "scaleStrategy": {"type": "object", "properties": {"workersToDelete": {"type": "array"}}},
                   "suspend": {"type": "boolean"}},
}
RAY_CLUSTER_SPEC = {
    "type": "object", "required": ["headGroupSpec"], "additionalProperties": False,
    "properties": {
        "rayVersion": {"type": "string", "pattern": r"^[0-9]+\.[0-9]+\.[0-9]+$"},
        "enableInTreeAutoscaling": {"type": "boolean"},
        "autoscalerOptions": {"type": "object", "additionalProperties": False, "properties": {
            "upscalingMode": {"enum": ["Default", "Aggressive", "Conservative"]},
            "idleTimeoutSeconds": {"type": "integer", "minimum": 0},
            "resources": RESOURCES, "image": {"type": "string"}, "imagePullPolicy": {"type": "string"},
            "env": {"type": "array", "items": ENV_VAR}, "envFrom": {"type": "array"},
            "securityContext": {"type": "object"}, "volumeMounts": {"type": "array"}, "version": {"enum": ["v1", "v2"]}}},
        "headGroupSpec": HEAD_GROUP,
        "workerGroupSpecs": {"type": "array", "items": WORKER_GROUP},
        "headServiceAnnotations": STRING_MAP,
        "gcsFaultToleranceOptions": {"type": "object", "required": ["redisAddress"]},
        "suspend": {"type": "boolean"},
        "managedBy": {"enum": ["ray.io/kuberay-operator", "kueue.x-k8s.io/multikueue"]},
    },
}
METADATA = {"type": "object", "required": ["name"],
            "properties": {"name": {"type": "string", "pattern": DNS1123, "maxLength": 63},
                           "namespace": {"type": "string", "pattern": DNS1123},
                           "labels": STRING_MAP, "annotations": STRING_MAP}}
RAYJOB = {
    "type": "object", "required": ["apiVersion", "kind", "metadata", "spec"],
    "properties": {
        "apiVersion": {"const": "ray.io/v1"}, "kind": {"const": "RayJob"}, "metadata": METADATA,
        "spec": {"type": "object", "additionalProperties": False, "required": ["entrypoint"],
                 "oneOf": [{"required": ["rayClusterSpec"]}, {"required": ["clusterSelector"]}],
                 "properties": {
                     "entrypoint": {"type": "string", "minLength": 1},
                     "submissionMode": {"enum": ["K8sJobMode", "HTTPMode", "InteractiveMode", "SidecarMode"]},
                     "runtimeEnvYAML": {"type": "string"}, "jobId": {"type": "string"}, "metadata": STRING_MAP,
                     "shutdownAfterJobFinishes": {"type": "boolean"},
                     "ttlSecondsAfterFinished": {"type": "integer", "minimum": 0},
                     "activeDeadlineSeconds": {"type": "integer", "minimum": 1},
                     "backoffLimit": {"type": "integer", "minimum": 0},
                     "entrypointNumCpus": {"type": "number", "minimum": 0},
                     "entrypointNumGpus": {"type": "number", "minimum": 0},
                     "entrypointResources": {"type": "string"},
                     "rayClusterSpec": RAY_CLUSTER_SPEC, "clusterSelector": STRING_MAP,
                     "submitterPodTemplate": POD_TEMPLATE,
                     "submitterConfig": {"type": "object", "properties": {"backoffLimit": {"type": "integer"}}},
                     "suspend": {"type": "boolean"},
                     "managedBy": {"enum": ["ray.io/kuberay-operator", "kueue.x-k8s.io/multikueue"]},
                     "deletionPolicy": {"enum": ["DeleteCluster", "DeleteWorkers", "DeleteSelf", "DeleteNone"]}}},
    },
}
RAYSERVICE = {
    "type": "object", "required": ["apiVersion", "kind", "metadata", "spec"],
    "properties": {
        "apiVersion": {"const": "ray.io/v1"}, "kind": {"const": "RayService"}, "metadata": METADATA,
        "spec": {"type": "object", "additionalProperties": False, "required": ["serveConfigV2", "rayClusterConfig"],
                 "properties": {
                     "serveConfigV2": {"type": "string", "minLength": 1},
                     "rayClusterConfig": RAY_CLUSTER_SPEC,
                     "serveService": {"type": "object"},
                     "upgradeStrategy": {"type": "object", "properties": {"type": {"enum": ["NewCluster", "None"]}}},
                     "excludeHeadPodFromServeSvc": {"type": "boolean"},
                     "serviceUnhealthySecondThreshold": {"type": "integer"},
                     "deploymentUnhealthySecondThreshold": {"type": "integer"}}},
    },
}
SCHEMAS = {"RayJob": RAYJOB, "RayService": RAYSERVICE}

_UNITS = {"": 1, "m": 1e-3, "k": 1e3, "M": 1e6, "G": 1e9, "T": 1e12, "P": 1e15,
          "Ki": 2 ** 10, "Mi": 2 ** 20, "Gi": 2 ** 30, "Ti": 2 ** 40, "Pi": 2 ** 50}


def quantity(value) -> float:
    """A Kubernetes resource quantity ("500m", "16Gi", 4) as a number."""
    m = re.fullmatch(r"([0-9]+(?:\.[0-9]+)?)(m|k|M|G|T|P|Ki|Mi|Gi|Ti|Pi)?", str(value))
    if not m:
        raise ValueError(f"not a resource quantity: {value!r}")
    return float(m.group(1)) * _UNITS[m.group(2) or ""]


def _cluster_spec(manifest: dict) -> dict | None:
    spec = manifest.get("spec") or {}
    return spec.get("rayClusterSpec") if manifest.get("kind") == "RayJob" else spec.get("rayClusterConfig")


def _semantic_errors(manifest: dict) -> list[str]:
    errors = []
    cluster = _cluster_spec(manifest) or {}
    groups = [("headGroupSpec", cluster.get("headGroupSpec") or {})]
    groups += [(f"workerGroupSpecs[{g.get('groupName')}]", g) for g in cluster.get("workerGroupSpecs") or []]
    for where, group in groups:
        if where != "headGroupSpec":
            lo, hi = group.get("minReplicas", 0), group.get("maxReplicas", 2147483647)
            if not lo <= group.get("replicas", lo) <= hi:
                errors.append(f"{where}: need minReplicas <= replicas <= maxReplicas, got {lo}, "
                              f"{group.get('replicas')}, {hi}")
        containers = ((group.get("template") or {}).get("spec") or {}).get("containers") or []
        for c in containers[:1]:  # KubeRay runs Ray in the first container
            image = str(c.get("image", ""))
            if ":" not in image.rsplit("/", 1)[-1] or image.endswith(":latest"):
                errors.append(f"{where}: image {image!r} needs a fixed tag (not 'latest')")
            requests = (c.get("resources") or {}).get("requests") or {}
            limits = (c.get("resources") or {}).get("limits") or {}
            for key in ("cpu", "memory"):
                if key not in limits:
                    errors.append(f"{where}: container {c.get('name')} has no {key} limit (Ray would size itself "
                                  f"from the node, not the pod)")
            for key, req in requests.items():
                if key in limits and quantity(req) > quantity(limits[key]):
                    errors.append(f"{where}: {key} request {req} exceeds its limit {limits[key]}")
            gpu = "nvidia.com/gpu"
            if (gpu in requests or gpu in limits) and (
                    gpu not in limits or quantity(requests.get(gpu, limits[gpu])) != quantity(limits[gpu])):
                errors.append(f"{where}: {gpu} requests must equal limits (an extended resource)")
    if cluster.get("enableInTreeAutoscaling") and not cluster.get("workerGroupSpecs"):
        errors.append("enableInTreeAutoscaling without worker groups: nothing to scale")
    if manifest.get("kind") == "RayService" and isinstance((manifest.get("spec") or {}).get("serveConfigV2"), str):
        errors += [f"serveConfigV2: {e}" for e in serve_config_errors(manifest["spec"]["serveConfigV2"])]
    return errors


def serve_config_errors(text: str) -> list[str]:
    """Problems Ray Serve itself would report for a serveConfigV2 text (its ServeDeploySchema)."""
    import yaml

    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        return [f"not valid YAML ({e})"]
    try:
        with warnings.catch_warnings():  # Ray Serve's models trip pydantic's deprecation warnings
            warnings.simplefilter("ignore")
            from ray.serve.schema import ServeDeploySchema
    except ImportError as e:  # ray is a dependency; say so rather than pass silently
        return [f"cannot check the Serve config without ray.serve ({e})"]
    try:
        ServeDeploySchema.model_validate(data)
    except Exception as e:  # noqa: BLE001 (pydantic's ValidationError; its message lists the fields)
        return [str(e).replace("\n", "; ")]
    return []


def validate_manifest(manifest: dict) -> list[str]:
    """Every problem found in one RayJob / RayService manifest ([] when it is valid)."""
    import jsonschema

    if not isinstance(manifest, dict) or manifest.get("kind") not in SCHEMAS:
        return [f"not a RayJob or RayService manifest (kind {manifest.get('kind') if isinstance(manifest, dict) else None!r})"]
    validator = jsonschema.Draft202012Validator(SCHEMAS[manifest["kind"]])
    errors = [f"{'/'.join(map(str, e.absolute_path)) or '<root>'}: {e.message}"
              for e in sorted(validator.iter_errors(manifest), key=lambda e: list(map(str, e.absolute_path)))]
    return errors or _semantic_errors(manifest)


def check_files(paths) -> dict[Path, list[str]]:
    """Validate YAML manifest files (folders: their *.yaml); returns {path: errors} for all of them."""
    import yaml

    files = []
    for p in map(Path, paths):
        files += sorted(p.glob("*.yaml")) if p.is_dir() else [p]
    if not files:
        raise FormatError(", ".join(map(str, paths)), None, "no manifest files (*.yaml) found")
    results = {}
    for path in files:
        if not path.is_file():
            raise FormatError(path, None, "no such file")
        try:
            documents = [d for d in yaml.safe_load_all(path.read_text(encoding="utf-8")) if d is not None]
        except yaml.YAMLError as e:
            mark = getattr(e, "problem_mark", None)
            raise FormatError(path, None if mark is None else mark.line + 1, f"not valid YAML ({e})") from e
        results[path] = [err for doc in documents for err in validate_manifest(doc)] if documents else ["empty file"]
    return results


__all__ = ["SCHEMAS", "validate_manifest", "serve_config_errors", "check_files", "quantity"]
