"""The gRPC planning service around ``compdiffuser.Planner`` (issue 4); nothing lives here yet."""
