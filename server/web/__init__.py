"""The console on the web: the FastAPI app and its routes, access control, the viser
scene and panel, and the live stream."""
