"""End-to-end recipes: the quickstart demo, world -> manifest -> teacher -> fit -> test (``demo``),
and the world teacher's own training (``world_teacher``)."""
