"""The client side of the planning service: ``PlannerClient`` (``client.client``, needs only numpy, grpcio
and protobuf), evaluation (``evaluate``, ``grid``, ``wallcheck``; the MuJoCo episodes are each env family's,
``compdiffuser.envs``), model cards, the demo and a reflection CLI (``call``)."""
