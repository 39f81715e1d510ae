"""The driving world: towns, actors, traffic control, weather and the route environment on highway-env."""
