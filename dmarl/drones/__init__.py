"""dmarl.drones"""
