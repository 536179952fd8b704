# ActiveNav on Kubernetes with KubeRay (docs/deployment.md, "A Ray cluster"). The image is the project's
# Dockerfile built with the ray extra:   docker build --build-arg EXTRAS=ray,onnx -t activenav:ray .
# A RayCluster of CPU workers (and one GPU worker for the predictor, where the cluster has GPUs), every pod
# mounting one shared volume at /shared (the workspace: data sets and models every node reads), and a RayJob
# that runs an experiment on it. `kubectl apply -f deploy/kuberay.yaml`; the job's logs show its progress.
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: activenav
spec:
  rayVersion: "2.60.0"
  headGroupSpec:
    rayStartParams:
      dashboard-host: "0.0.0.0"
      num-cpus: "0"  # the head schedules; the workers run the servers and agents
    template:
      spec:
        containers:
          - name: ray-head
            image: activenav:ray
            resources:
              limits: {cpu: "2", memory: 8Gi}
            volumeMounts: [{name: shared, mountPath: /shared}]
        volumes: [{name: shared, persistentVolumeClaim: {claimName: activenav-shared}}]
  workerGroupSpecs:
    - groupName: cpu
      replicas: 8
      minReplicas: 1
      maxReplicas: 64
      rayStartParams: {}
      template:
        spec:
          containers:
            - name: ray-worker
              image: activenav:ray
              resources:
                limits: {cpu: "8", memory: 16Gi}
              volumeMounts: [{name: shared, mountPath: /shared}]
          volumes: [{name: shared, persistentVolumeClaim: {claimName: activenav-shared}}]
    - groupName: gpu
      replicas: 0
      minReplicas: 0
      maxReplicas: 4
      rayStartParams: {}
      template:
        spec:
          containers:
            - name: ray-worker
              image: activenav:ray
              resources:
                limits: {cpu: "8", memory: 32Gi, nvidia.com/gpu: 1}
              volumeMounts: [{name: shared, mountPath: /shared}]
          volumes: [{name: shared, persistentVolumeClaim: {claimName: activenav-shared}}]
---
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: activenav-table2
spec:
  clusterSelector:
    ray.io/cluster: activenav
  entrypoint: activenav-research reproduce table2 --scale paper --ray auto --out /shared/reproduce-paper --resume
