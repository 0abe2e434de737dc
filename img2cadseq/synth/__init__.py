"""Generated parts: the hand-written families (`families`), the random CAD-Recode-style
generator (`random_parts`, its sketch regions in `random_regions`), the choice between them
(`generators`) and writing a batch to disk (`batch`)."""
