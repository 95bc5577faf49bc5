"""The ZeroMQ plumbing every service shares (the parameter server, its clients, the planner
service): endpoint checks and binding with clear errors (`transport.endpoint`), and CURVE
keys with the ZAP allow-list (`transport.security`). Below every other package but the
game, so that the planner service can use it without knowing the training protocol."""
from __future__ import annotations

from .endpoint import (BindError, Endpoint, EndpointError, bind_socket, check_endpoint,
                       connect_socket, parse_endpoint, same_address)

__all__ = ["BindError", "Endpoint", "EndpointError", "bind_socket", "check_endpoint",
           "connect_socket", "parse_endpoint", "same_address"]
