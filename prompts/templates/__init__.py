"""Versioned prompt templates, `<task>.v<N>.md` (a package so setuptools ships the files as package data)."""
