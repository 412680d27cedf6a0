"""Shipped model meshes (.obj, metres, y up), written by `jaxflip.mesh_sdf.write_models`.

python -m jaxflip.data            # regenerate lighthouse.obj, bridge.obj, farm_house.obj
"""
