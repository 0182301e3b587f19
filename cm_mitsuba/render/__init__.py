"""Mitsuba rendering: cameras and rigs, the AOV passes and PBR renders, Mitsuba scene XML read and
written. Imports mesh, fields, io and the plugins."""
