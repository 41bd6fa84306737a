"""Data: the procedural generator (``synthetic``), benchmark readers (``readers``, lazy), torch
datasets (``datasets``) and the bundled sample pair (``sample``). May import ``core`` only."""
