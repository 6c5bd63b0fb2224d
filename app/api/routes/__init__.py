"""One router per resource, each mounted by ``app.main.create_app``."""
