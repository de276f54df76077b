"""One module per schema revision. A package only so that a non-editable install ships the scripts."""
