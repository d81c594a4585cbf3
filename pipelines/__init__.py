"""Jobs that read the catalog, call umat_al, and write back."""
