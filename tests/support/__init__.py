"""Helpers shared by the tests: request bodies, database URLs, live servers, reference solvers, a tiny policy."""
