"""Training-side utilities: demonstration recording, datasets and trainers."""
