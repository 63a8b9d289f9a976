"""Plumbing shared by the HTTP services (admin, file server): bearer authentication,
problem responses, request dependencies and the access rules.

The services' own contexts satisfy :class:`shared.api.deps.ServiceContext`; nothing here
imports a service.
"""
