"""The library's internals: nothing here is public (the public names are `shapeflow_model.PUBLIC`)."""
