"""Providers behind one protocol per family (``cmgpipe.models.base``): normal estimators (pca, jet, gt,
cmgnet), orienters, denoisers and reconstructors. Stages call into models; models never import stages."""
