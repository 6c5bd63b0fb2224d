"""The REST API of the labelling web app: routers, dependencies, request and response models."""
