"""Capture server: triggers clients, ANDs partial hulls, triangulates features, shows and records (issue: live capture)."""
