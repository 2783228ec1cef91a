"""Studies that make the project's figures and tables (scripts in analysis/ call these)."""
