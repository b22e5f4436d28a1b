# The REST service: takes uploads, queues campaigns, and submits them to the DaskCluster's
# scheduler; its files live in the S3 store, its state in PostgreSQL.
apiVersion: v1
kind: Service
metadata:
  name: tessera
  labels: {app.kubernetes.io/name: tessera, app.kubernetes.io/part-of: tessera}
spec:
  selector: {app.kubernetes.io/name: tessera}
  ports:
    - {name: http, port: 80, targetPort: http}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: tessera
  labels: {app.kubernetes.io/name: tessera, app.kubernetes.io/part-of: tessera}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: tessera}
  template:
    metadata:
      labels: {app.kubernetes.io/name: tessera, app.kubernetes.io/part-of: tessera}
    spec:
      containers:
        - name: tessera
          image: ghcr.io/example/tessera:0.1.0
          args: [tessera, serve, --host, 0.0.0.0, --port, "8000", --data-dir, /data]
          ports:
            - {name: http, containerPort: 8000}
          env:
            - {name: TESSERA_CLUSTER, value: "tcp://tessera-scheduler:8786"}
            - {name: TESSERA_STORAGE_URL, value: "s3://tessera/data"}
            - {name: TESSERA_S3_ENDPOINT_URL, value: "http://tessera-s3:9000"}
            - {name: TESSERA_SCRATCH_DIR, value: /scratch}
            - name: TESSERA_DATABASE_URL
              valueFrom: {secretKeyRef: {name: tessera-secrets, key: database-url}}
            - name: TESSERA_ADMIN_KEY
              valueFrom: {secretKeyRef: {name: tessera-secrets, key: admin-key}}
            - name: TESSERA_SECRET_KEY
              valueFrom: {secretKeyRef: {name: tessera-secrets, key: secret-key}}
            - name: AWS_ACCESS_KEY_ID
              valueFrom: {secretKeyRef: {name: tessera-secrets, key: s3-access-key}}
            - name: AWS_SECRET_ACCESS_KEY
              valueFrom: {secretKeyRef: {name: tessera-secrets, key: s3-secret-key}}
          readinessProbe:
            httpGet: {path: /api/v1/health, port: http}
            periodSeconds: 10
          livenessProbe:
            httpGet: {path: /api/v1/health, port: http}
            initialDelaySeconds: 30
            periodSeconds: 30
          resources:
            requests: {cpu: 500m, memory: 1Gi}
            limits: {memory: 4Gi}
          volumeMounts:
            - {name: data, mountPath: /data}
            - {name: scratch, mountPath: /scratch}
      volumes:
        - name: data
          emptyDir: {}
        - name: scratch
          emptyDir: {sizeLimit: 20Gi}
