"""The operator's web HMI: a child process of the operations process that serves one
page over HTTP and talks to the daemon through the control socket, like ``cellctl``.
See :mod:`controller.hmi.server` and ``docs/operations.md`` ("Web HMI")."""
