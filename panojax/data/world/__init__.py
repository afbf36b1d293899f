"""The embedded world: scene generators (basic, varied, transfer), their materials and
furniture, and the exact ray caster they share (`raycast`)."""
