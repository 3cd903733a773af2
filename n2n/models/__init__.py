"""Model components of Narrate2Nav; each kind registers its plugins on import."""
