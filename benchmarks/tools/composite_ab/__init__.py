"""Standalone A/B harness for render_cpu.cpp versions (ab.sh drives it; dump_scene writes its scene)."""
