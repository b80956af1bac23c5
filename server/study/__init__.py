"""The participant-facing study app: models, schemas, repository, service, routes, ws."""
