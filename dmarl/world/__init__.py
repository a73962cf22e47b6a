"""dmarl.world"""
