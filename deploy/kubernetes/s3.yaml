# An S3 endpoint for the capture files, tile results and mosaics (MinIO, single node). Point
# TESSERA_S3_ENDPOINT_URL at your institution's object store instead and drop this file if you have one.
apiVersion: v1
kind: Service
metadata:
  name: tessera-s3
  labels: {app.kubernetes.io/name: tessera-s3, app.kubernetes.io/part-of: tessera}
spec:
  selector: {app.kubernetes.io/name: tessera-s3}
  ports:
    - {name: s3, port: 9000, targetPort: 9000}
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: tessera-s3-data
  labels: {app.kubernetes.io/part-of: tessera}
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests: {storage: 500Gi}   # a 1.2-gigapixel ceiling's input is over 100 GB
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: tessera-s3
  labels: {app.kubernetes.io/name: tessera-s3, app.kubernetes.io/part-of: tessera}
spec:
  replicas: 1
  strategy: {type: Recreate}
  selector:
    matchLabels: {app.kubernetes.io/name: tessera-s3}
  template:
    metadata:
      labels: {app.kubernetes.io/name: tessera-s3, app.kubernetes.io/part-of: tessera}
    spec:
      containers:
        - name: minio
          image: minio/minio:latest
          args: [server, /data]
          ports:
            - {name: s3, containerPort: 9000}
          env:
            - name: MINIO_ROOT_USER
              valueFrom: {secretKeyRef: {name: tessera-secrets, key: s3-access-key}}
            - name: MINIO_ROOT_PASSWORD
              valueFrom: {secretKeyRef: {name: tessera-secrets, key: s3-secret-key}}
          readinessProbe:
            httpGet: {path: /minio/health/ready, port: 9000}
            periodSeconds: 5
          resources:
            requests: {cpu: 500m, memory: 1Gi}
            limits: {memory: 4Gi}
          volumeMounts:
            - {name: data, mountPath: /data}
      volumes:
        - name: data
          persistentVolumeClaim: {claimName: tessera-s3-data}
