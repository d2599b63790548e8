"""Generated gRPC stubs of the CompDiffuser planning API (see proto/)."""
