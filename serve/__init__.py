"""Ray Serve application of Img2CADSeq: batch reconstruction over HTTP (`serve run
serve/config.yaml`, or `img2cadseq serve --checkpoint RUN`). See serve/app.py."""
