"""Tools that test the product rather than measure a model: fuzzing what it reads from outside."""
