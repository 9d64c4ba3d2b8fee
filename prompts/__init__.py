"""Prompt templates and the rule-based stub's concept knowledge (package data)."""
