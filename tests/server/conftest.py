from policy_fixtures import _one_thread, policy  # noqa: F401  (pytest fixtures)
