"""Error analysis: self-contained HTML pages of one submission, or two compared frame by frame."""
