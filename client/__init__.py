"""The client side of the planning service: ``PlannerClient`` (``client.client``, needs only numpy, grpcio
and protobuf), the MuJoCo episode runner (``client.episodes``), evaluation (``evaluate``, ``grid``,
``wallcheck``), model cards, figures, the demo and a reflection CLI (``call``)."""
