"""Shipped robots and scenes."""
