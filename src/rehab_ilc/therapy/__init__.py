"""Therapy sessions: protocols, a patient record, learning carried from session to session, progress reports."""
