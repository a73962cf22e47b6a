"""dmarl.features"""
