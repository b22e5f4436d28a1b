"""tessera service: FastAPI front end."""
