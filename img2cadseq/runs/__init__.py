"""Run folders: their layout (`layout`), loading their trained stages (`stages`) and
exporting one as the shipped model (`export`)."""
from img2cadseq.runs.layout import SHIPPED_RUN, RunLayout, portable_name, resolve_run
from img2cadseq.runs.stages import describe, load_generator, load_image2points, load_tokenizer, load_tokens

__all__ = ["SHIPPED_RUN", "RunLayout", "portable_name", "resolve_run", "describe", "load_generator",
           "load_image2points", "load_tokenizer", "load_tokens"]
