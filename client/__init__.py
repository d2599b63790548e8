"""Client library and MuJoCo episode runner (issues 3 and 4); nothing lives here yet."""
