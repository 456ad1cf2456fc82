"""OpenCL C sources of the clbvh kernels, shipped as package data."""
