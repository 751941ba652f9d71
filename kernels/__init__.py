"""Taichi kernels, one stage per module. They take ndarrays only, so they run on cpu, cuda and vulkan alike.

Import a kernel module only after ``onlinepg_ti.backend.init`` has chosen the arch.
"""
