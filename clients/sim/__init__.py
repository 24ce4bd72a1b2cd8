"""robosuite simulator side: environment construction, seeding and scripted experts."""
