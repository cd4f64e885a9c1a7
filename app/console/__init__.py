"""The console: control loop, backend API, 3-D scene."""
