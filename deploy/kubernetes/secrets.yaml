# Secrets of the tessera service: replace every value before `kubectl apply -k deploy/kubernetes`
# (or create the Secret yourself: kubectl create secret generic tessera-secrets --from-literal=...).
apiVersion: v1
kind: Secret
metadata:
  name: tessera-secrets
  labels: {app.kubernetes.io/part-of: tessera}
type: Opaque
stringData:
  admin-key: change-me-admin-key            # header X-Admin-Key: may create institutions
  secret-key: change-me-a-32-character-secret-key  # signs viewer links
  postgres-password: change-me-postgres
  database-url: postgresql+psycopg2://tessera:change-me-postgres@tessera-postgres:5432/tessera
  s3-access-key: tessera
  s3-secret-key: change-me-s3-secret
